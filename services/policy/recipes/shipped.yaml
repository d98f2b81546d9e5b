# The shipped policy's SAC stage (services/policy/trained): TrainConfig, every field.
#   swervenav train --config services/policy/recipes/shipped.yaml --out runs/policy
# `make policy` runs it after the clone stage (clone.yaml), which writes runs/clone.
# Options given beside --config override these values; an unknown key is refused.
# Provenance, budget and results: services/policy/trained/MODEL_CARD.md.

mode: hierarchical            # SAC -> fuzzy controller -> wheels (the method)
seed: 0

# the start: the clone's actor, its mode head included
init_actor: runs/clone        # the clone stage's output
init_std: 0.1                 # sampling std before tanh (a clone never fitted one)
prior_weight: 5.0             # TD3+BC-style pull towards the frozen clone (holds its mode choice too)
critic_warmup: 5000           # critic-only updates first
learning_starts: 16000        # warm-up transitions, driven by the clone
warmup: policy                # (with init_actor the actor drives the warm-up ...)
demo_envs: 0                  # (... and no demonstrator envs)
bc_steps: 0

# the state and the controller (velocity/steer follow from init_actor's policy.json)
velocity_in_state: true       # + the measured body twist
steer_in_state: true          # + the four measured wheel angles: 48 values
min_dwell: 2.0                # [s] the fuzzy controller's minimum time in a mode
paper_exact_fuzzy: false

# episodes: A* routes only, with a 2 m carrot (the evaluation's task)
route_frac: 1.0
route_min: 3.0
route_max: 12.0
route_steps: 300
route_lookahead: 2.0
max_steps: 100                # point-goal episodes (none here, route_frac 1)
min_dist: 1.5
max_dist: 5.0
layouts: 128                  # procedural floors per pool (S1-S3 never)
tasks_per_layout: 8
difficulty: 1.0
structure: 0.0
curriculum: true
curriculum_start: 0.8
curriculum_success: 0.7
curriculum_step: 0.1

# the method's reward (no shaping)
reward: paper
time_penalty: 0.0
realise_weight: 0.0
yaw_weight: null

# the schedule and the stop: exactly this many updates
envs: 8
updates_per_step: 1
threads: 1
episodes: 2459
max_updates: 53186
time_limit_min: 0.0
checkpoint_every: 200
warmup_noise: 0.3
warmup_hold: 10
demo_until: 0.4

sac:
  hidden: 512
  gamma: 0.99
  tau: 0.005
  lr_actor: 0.0003
  lr_critic: 0.0003
  lr_alpha: 0.0003
  batch_size: 128
  buffer_size: 500000
  init_alpha: 0.01            # initial entropy temperature (the method's is 0.2)
  autotune: true
  modes: 0                    # (the run takes init_actor's mode head: 4)
  n_step: 1                   # one-step targets (the method's)
  critic_hidden: null         # critics as wide and deep as the actor ...
  critic_layers: 2
  critic_layernorm: false     # ... without DroQ's LayerNorm or dropout
  critic_dropout: 0.0

train_scenarios: random procedural layouts only (S1, S2, S3 are held out for evaluation)
