# realise.yaml on one deployment map: site training on S2 (random start-goal pairs, never its 33 tasks).
#   swervenav train --config experiments/sac/site_s2.yaml --out runs/site_s2 --seed 0
# The paper's actor (2x512 tanh-Gaussian, the twist; the fuzzy layer picks the mode), the
# 56-value Markov state, the arrival reward, A* routes with the 2 m carrot timed like the
# evaluation, n-step targets and DroQ-style critics. Results: LOG.md.

mode: hierarchical
episodes: 100000              # bounded by the time limit below
time_limit_min: 40.0

# the state: the method's 41 values + twist + wheel angles + the fuzzy layer's state
velocity_in_state: true
steer_in_state: true
fuzzy_in_state: true

# the reward and the episodes
reward: arrival
realise_weight: 0.03          # R_realise = -0.03 |a - P(a)|_1: what the mode drops costs (a full step of progress is 0.075)
route_frac: 1.0               # every episode is a route (A* path, 2 m carrot)
route_min: 3.0
route_max: 12.0
route_steps: 0                # each route's evaluation limit, T = 20 s + 4 s/m L*
site: S2                      # every episode on S2 (its own tasks excluded)
curriculum: false             # (it moves point goals only)

# data and updates
envs: 16
updates_per_step: 4           # update-to-data ratio 1/4
learning_starts: 4000
warmup: demo                  # goal-seeking heuristic with noise
demo_envs: 0
sac:
  hidden: 512                 # the actor: 2 x 512, as the paper
  critic_hidden: 256          # critics are not deployed: smaller, regularised
  critic_layernorm: true
  critic_dropout: 0.01
  n_step: 3
