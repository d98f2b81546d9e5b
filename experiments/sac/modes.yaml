# arrival.yaml with mode actions: SAC picks the motion mode (its own soft-Q and entropy) and a twist inside it.
#   swervenav train --config experiments/sac/modes.yaml --out runs/modes --seed 0
# The paper's actor (2x512, tanh-Gaussian) with a mode head: pi(k|s) over SM/OM/LM/RM and one
# mean per mode; the fuzzy layer still selects the mode from the decoded twist, which is
# feasible in k by construction (networks.py). The rest is arrival.yaml's: the 56-value state, the arrival reward, A* routes with the 2 m carrot timed like the
# evaluation, n-step targets and DroQ-style critics. Results: LOG.md.

mode: hierarchical
episodes: 100000              # bounded by the time limit below
time_limit_min: 55.0

# the state: the method's 41 values + twist + wheel angles + the fuzzy layer's state
velocity_in_state: true
steer_in_state: true
fuzzy_in_state: true

# the reward and the episodes
reward: arrival
route_frac: 1.0               # every episode is a route (A* path, 2 m carrot)
route_min: 3.0
route_max: 12.0
route_steps: 0                # each route's evaluation limit, T = 20 s + 4 s/m L*
structure: 0.5                # half the floors have aisles, doors, a pillar grid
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
  modes: 4                    # the actor's mode head: one mean per mode, logits pi(k|s) ...
  mode_actions: true          # ... trained as a discrete action by its own soft-Q (hybrid SAC), twists decoded inside the mode's feasible set
  mode_entropy: 0.5           # [nats] target entropy of the mode choice (uniform: 1.39)
