# Dynamic Window Approach parameters (services/planner/dwa.py, DWAParams).
# Velocity and acceleration limits come from the robot config (services/common/robot.yaml).
horizon: 2.5               # [s] forward simulation time
sim_dt: 0.2                # [s] forward simulation step
n_vx: 7                    # samples of vx in the dynamic window
n_vy: 5                    # samples of vy
n_wz: 5                    # samples of wz
vx_min: -0.2               # [m/s] slowest (reverse) vx
safety_margin: 0.1         # [m] least footprint clearance of an admissible trajectory
clearance_saturation: 1.0  # [m] clearance cost is 0 beyond this
voxel: 0.05                # [m] LiDAR points thinned to one per voxel
w_goal: 1.0                # [1/m] goal distance at the trajectory end
w_heading: 0.8             # [1/rad] heading error towards the goal at the trajectory end
heading_dist: 1.0          # [m] heading term fades out inside this goal distance
w_clearance: 0.4           # [-] (c_sat - c_min) / c_sat
w_velocity: 0.6            # [s/m] |v_desired - v_towards_goal|
w_vy: 0.1                  # [s/m] |vy| usage
w_wz: 0.05                 # [s/rad] |wz| usage
brake_gain: 0.8            # [-] v_desired = min(vx_max, gain * sqrt(2 ax_max d_goal))
stop_dist: 0.03            # [m] inside this goal distance the robot only brakes
realisable: true          # roll samples out as the fuzzy controller will execute them
predict_movers: true      # moving clusters checked where they will be (services/planner/movers.py; needs the odometry pose)
