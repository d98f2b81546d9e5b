# Timed Elastic Band parameters (services/planner/teb.py, TEBParams).
# Velocity and acceleration limits come from the robot config (services/common/robot.yaml).
dt_ref: 0.3                  # [s] desired time between poses
dt_hysteresis: 0.1           # [s] resize when |dt_i - dt_ref| exceeds this
dt_min: 0.02                 # [s] shortest interval
dt_max: 2.0                  # [s] longest interval
n_min: 3                     # fewest poses
n_max: 30                    # most poses
n_circles: 3                 # footprint circles along the body length (they cover the rectangle)
min_obstacle_dist: 0.1       # [m] hard clearance of the circles
inflation_dist: 0.5          # [m] soft clearance of the circles
w_time: 1.0                  # [1/s^2] time optimality
w_obstacle: 50.0             # [1/m] hard clearance
w_inflation: 2.0             # [1/m] soft clearance
w_velocity: 20.0             # [s/m] velocity limits
w_accel: 5.0                 # [s^2/m] acceleration limits
w_smooth: 1.0                # [1/m] position second difference
w_smooth_theta: 0.5          # [1/rad] heading second difference
w_backward: 2.0              # [s/m] reverse vx
w_lateral: 1.0               # [s/m] sideways vy: the band faces the way it goes (TEB's weight_kinematics_nh)
outer_iterations: 2          # resize + optimise rounds per control step
inner_iterations: 4          # Levenberg-Marquardt steps per round
explore_outer_iterations: 3  # rounds per candidate band when re-planning
explore_cooldown: 5          # control steps between re-plans while no collision-free band is found
lm_lambda: 0.01              # [-] initial Levenberg-Marquardt damping
goal_reinit_dist: 1.0        # [m] re-initialise the band when the goal jumps farther
stop_dist: 0.03              # [m] inside this goal distance the robot only brakes
check_horizon: 1.5           # [s] band time checked exactly (rectangle footprint) before moving
grid_resolution: 0.15         # [m] cell of the local grid that routes a blocked band
grid_margin: 4.5             # [m] the local grid spans the robot and the goal plus this
voxel: 0.05                  # [m] LiDAR points thinned to one per voxel
point_range: 6.0             # [m] points farther from the robot are ignored
realisable: true             # send the executable twist that best tracks the band (false: its first twist)
track_time: 1.0              # [s] band time whose pose the sent twist is scored against
track_heading: 1.4           # [m/rad] heading error against position error: a corner's travel per rad (half-diagonal 1.37 m)
n_track: 5                   # twist samples per axis of the dynamic window that may be sent
predict_movers: true          # hold tracked moving clusters where they will be when the band passes (services/planner/movers.py)
