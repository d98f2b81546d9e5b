# The one home of the robot's parameters (Wang et al., 4WISD AGV).
# Another robot is another file like this one: `RobotConfig.load(path)`.
name: 4wisd-agv
wheelbase: 2.03          # L [m], front to rear axle, along body x
track: 1.02              # W [m], left to right wheel, along body y
wheel_radius: 0.2        # [m]
wheel_width: 0.12        # [m]
mass: 300.0              # M [kg], whole robot
body_height: 0.35        # [m], chassis box height (URDF)
body_clearance: 0.15     # [m], chassis bottom above the floor
footprint_length: 2.40   # [m], chassis outline along x (wheels inside it)
footprint_width: 1.30    # [m], chassis outline along y
steer_limit_deg: 45.0    # [deg], max |steering| in SM and OM (R_min of about 1.5 m)
steer_range_deg: 90.0    # [deg], mechanical steering joint range (LM needs 90)
steer_rate_deg: 120.0    # [deg/s], max steering rate
vx_max: 0.75             # [m/s]
vy_max: 0.35             # [m/s]
wz_max: 0.32             # [rad/s]
ax_max: 1.0              # [m/s^2], body acceleration limit (DWA window)
ay_max: 1.0              # [m/s^2]
awz_max: 1.0             # [rad/s^2]
wheel_speed_max: 1.2     # [m/s], max wheel rim speed
