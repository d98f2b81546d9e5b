# rlpd.yaml with a failure replay: the last 20 transitions before each of the agent's
# collisions also go to a replay of their own, 16 of every batch of 128 (DWA's data stay
# at 64). As run (LOG.md, "Longer, and a failure replay"): not from scratch, but as a
# continuation of rlpd.yaml's 95-minute checkpoints to the plain continuation's update
# counts (203-204k), with these two fields set in each run's config.json. It made the
# policy worse (fresh routes 66.7 % against 74.9 %, S1-S3 28 against 41 of 90).

mode: hierarchical
episodes: 100000
time_limit_min: 95.0
velocity_in_state: true
steer_in_state: true
fuzzy_in_state: true
reward: arrival
route_frac: 1.0
route_min: 3.0
route_max: 12.0
route_steps: 0
structure: 0.5
curriculum: false
envs: 16
updates_per_step: 4
learning_starts: 2000
warmup: policy
demonstrator: dwa
demo_envs: 4
demo_until: 1.0
demo_share: 0.5
fail_share: 0.125             # the failure replay's share of every batch
fail_window: 20               # the transitions before each collision it keeps
sac:
  hidden: 512
  critic_hidden: 256
  critic_layernorm: true
  critic_dropout: 0.01
  n_step: 3
