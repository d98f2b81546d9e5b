# arrival.yaml with the evaluation's DWA as a demonstrator whose data are half of every batch (RLPD).
#   swervenav train --config experiments/sac/rlpd.yaml --out runs/rlpd --seed 0
# DWA drives 4 of the 16 route envs for the whole run, on the same floors, states and
# reward; its transitions go to a replay of their own and every batch of 128 draws 64
# from it (RLPD's symmetric sampling, Ball et al. 2023). There is no cloning loss: the
# actor follows the critics, which learn the value of DWA's goal-reaching data by the
# same TD target as the agent's. The rest is arrival.yaml's: the paper's actor (2x512
# tanh-Gaussian, the twist; the fuzzy layer picks the mode), the 56-value state, the
# arrival reward, A* routes with the 2 m carrot timed like the evaluation, n-step
# targets and DroQ-style critics (LayerNorm, as RLPD asks). Results: LOG.md.

mode: hierarchical
episodes: 100000              # bounded by the time limit below
time_limit_min: 95.0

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
learning_starts: 2000         # the agent's own transitions before the first update
warmup: policy                # the (untrained) actor explores from the start, as in RLPD
demonstrator: dwa             # the evaluation's DWA planner (services/planner/dwa.yaml)
demo_envs: 4                  # it drives envs 0-3 ...
demo_until: 1.0               # ... for the whole run
demo_share: 0.5               # half of every batch from its replay
sac:
  hidden: 512                 # the actor: 2 x 512, as the paper
  critic_hidden: 256          # critics are not deployed: smaller, regularised
  critic_layernorm: true
  critic_dropout: 0.01
  n_step: 3
