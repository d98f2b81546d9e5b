# The shipped policy's first stage, the clone SAC starts from: ImitateConfig, every field.
#   python -m experiments.imitation clone --config services/policy/recipes/clone.yaml --out runs/clone
# The clone is the imitation experiment's code (experiments/imitation/imitate.py): the product
# never imports it, but the shipped policy starts from what it makes. `make policy` runs this,
# then the SAC stage (shipped.yaml). Options given beside --config override these values.

seed: 0
expert: dwa                   # DWA drives the first routes and labels every state ...
expert_view: points           # ... planning on the LiDAR points
expert_margin: 0.25           # [m] least footprint clearance of its trajectories (dwa.yaml's own: 0.1)

# the data: procedural routes (never S1-S3), then DAgger rounds driven by the clone
episodes: 120                 # DWA's routes
dagger: 6                     # DAgger rounds ...
dagger_episodes: 60           # ... of this many routes the clone drives, labelled by DWA
shield: true                  # the clone drives through the safety shield in the DAgger rounds
dist_min: 3.0                 # [m] straight-line start-goal distance of a route
dist_max: 12.0
lookahead: 2.0                # [m] the carrot along the A* path (the evaluation's)
structure: 0.0
min_dwell: null               # the fuzzy controller's default dwell in every rollout
workers: 1                    # one process: all routes from one random stream (as the shipped clone was made)

# the state and the actor
velocity_in_state: true       # + the measured body twist
steer_in_state: true          # + the four wheel angles: 48 values
hidden: 512
mode_head: true               # one mean per motion mode and logits that pick one
w_mode: 0.1                   # the logits' cross-entropy against the twist MSE
signed_head: false            # (the variants that did not ship: experiments/imitation/variants.py)
residual: false
mode_hidden: 0

# the fits
steps: 8000                   # gradient steps per fit
batch: 256
lr: 0.0003
threads: 1

# the selection: the chained actor and 2 fresh fits, the best on 40 held-out procedural routes
select: 3
val_routes: 40
val_seed: 1000003
select_steps: null
select_anneal: false
ema_decay: 0.999

# offline relabelling (not used here)
augment: 0
soft: null
final_steps: null
data: null
