# Safety shield parameters (services/planner/shield.py, ShieldParams): a minimally invasive
# filter between a learned local policy and the fuzzy controller.
# Velocity and acceleration limits come from the robot config (services/common/robot.yaml).
horizon: 1.5               # [s] a command must stay clear if held this long (braking from 0.75 m/s takes 0.75 s)
sim_dt: 0.1                # [s] forward simulation step
n_vx: 9                    # samples of vx in the dynamic window (the fallback set)
n_vy: 7                    # samples of vy
n_wz: 7                    # samples of wz
vx_min: -0.2               # [m/s] slowest (reverse) vx of the fallback set
safety_margin: 0.1         # [m] least footprint clearance of an admissible command
voxel: 0.05                # [m] LiDAR points thinned to one per voxel
fallback: nearest          # a request that fails the check: "nearest" admissible command, or "dwa" (DWA drives for `hold`)
hold: 2.0                  # [s] fallback dwa: how long DWA drives once a request failed (renewed while they keep failing)
predict_movers: true       # moving clusters checked where they will be (services/planner/movers.py; needs the odometry pose)
