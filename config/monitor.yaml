# falm_monitor parameters (ROS 2 parameter file; also read by `falm replay`).
# Every parameter of the schema (falm_monitor/config/schema.py) with its default; this
# file is written by `python -m falm_monitor.config config/monitor.yaml`.
# Weights: divide each component by its tracking tolerance, so that ||dX|| = 1
# means 'at tolerance'; amplitude_floor and amplitude_limit are in those units.
/**:
  ros__parameters:
    # navigation state topic (relative, remappable)
    state_topic: state
    # reference (guidance) topic
    reference_topic: reference
    # message type of the state topic one of nav_msgs/msg/Odometry, geometry_msgs/msg/PoseStamped, geometry_msgs/msg/PoseWithCovarianceStamped, geometry_msgs/msg/TwistStamped, geometry_msgs/msg/TransformStamped, tf2_msgs/msg/TFMessage, sensor_msgs/msg/Imu, sensor_msgs/msg/NavSatFix, std_msgs/msg/Float64MultiArray
    state_type: nav_msgs/msg/Odometry
    # message type of the reference topic one of nav_msgs/msg/Odometry, geometry_msgs/msg/PoseStamped, geometry_msgs/msg/PoseWithCovarianceStamped, geometry_msgs/msg/TwistStamped, geometry_msgs/msg/TransformStamped, tf2_msgs/msg/TFMessage, sensor_msgs/msg/Imu, sensor_msgs/msg/NavSatFix, std_msgs/msg/Float64MultiArray
    reference_type: nav_msgs/msg/Odometry
    # child frame whose pose is the state, when state_type is tf2_msgs/msg/TFMessage
    state_tf_child: ''
    # child frame whose pose is the reference, when reference_type is tf2_msgs/msg/TFMessage
    reference_tf_child: ''
    # perturbation components, in order: position, velocity, attitude, angular_rate, array one of position, velocity, attitude, angular_rate, array
    components: [position, velocity]
    # one value (all elements), one per component, one per element, or n*n values: a full matrix W row by row (S^(-1/2) of the nominal covariance S: falm calibrate); dX = W (state - reference); 1/tolerance makes ||dX|| = 1 the tolerance range [-1e+12, 1e+12]
    weights: [1.0]
    # Float64MultiArray element indices used by the 'array' component range [0, 1e+06]
    array_indices: [0]
    # compare in the x-y plane only: x, y, vx, vy, heading, yaw rate (wheeled robots); alignment fits a planar transform
    planar: false
    # optional topic that marks guidance phase changes (gain steps, re-targeting): a message whose payload differs from the last one's is a change (any type; phase_floors name phases by std_msgs/String text)
    phase_topic: ''
    # message type of phase_topic (the node subscribes to it; the replay compares payloads, whatever the type)
    phase_type: std_msgs/msg/String
    # frame of nav_msgs/Odometry's twist: child (REP 105: child_frame_id, rotated into the pose frame before comparing) or header (publishers that put it in the pose frame) one of child, header
    twist_frame: child
    # check: never compare state and reference given in different frames without a transform or an alignment; ignore: compare them as they are one of check, ignore
    frame_policy: check
    # frame in which dX is formed, via TF (empty: the state's frame)
    target_frame: ''
    # a transform is used this far beyond its newest (or before its oldest) sample, held, never extrapolated [s] range [0, 1e+06]
    tf_tolerance_s: 0.1
    # how much TF history is kept for interpolation [s] range (0, 1e+06]
    tf_buffer_s: 10.0
    # fit the state (an estimate) to the reference (ground truth) before comparing: none, origin (first pose), se3 or sim3 (Umeyama) one of none, origin, se3, sim3
    align: none
    # seconds from the start of the overlap used to fit the alignment (0: all of it offline; the node needs a positive value) [s] range [0, 1e+09]
    align_s: 0.0
    # added to every state stamp (a state log stamped from 0 against epoch stamps) [s] range [-1e+12, 1e+12]
    state_time_offset_s: 0.0
    # a reference older than this makes no sample (counted 'stale_reference') [s] range (0, inf]
    reference_timeout_s: 0.5
    # a state is held until a reference stamped at or after it arrives, then compared with the reference interpolated at its stamp; it waits at most this long (at most window_s), then is extrapolated or rejected; the alarm's extra latency [s] range [0, 3600]
    reference_wait_s: 1.5
    # a state whose wait ran out is compared with the reference extrapolated at most this far (counted 'extrapolated'; beyond it 'beyond_extrapolation') [s] range [0, 1e+06]
    max_extrapolation_s: 0.2
    # how much reference history is kept for interpolation [s] range (0, 1e+06]
    reference_buffer_s: 2.0
    # time stamp of a sample: message header stamp or receive time one of header, receive
    time_source: header
    # reliability of the two subscriptions (best_effort accepts both); qos_overrides./TOPIC.subscription.reliability (and durability, history, depth) override it per input, never contradicting it one of best_effort, reliable
    qos_reliability: best_effort
    # history depth of the two subscriptions (100 ms of a 1 kHz input) range [1, 100000]
    qos_depth: 100
    # also publish alpha, beta, j_risk, p_bound and log_norm as Float64 topics of their own; false: only falm/indicators, which carries them all (each publish costs rclpy about 0.1 ms, the node's limit at input rates near 1 kHz; the replay's output bag always has them)
    publish_scalars: true
    # the scalar topics (alpha, beta, j_risk, p_bound, log_norm) are published at most this often, on the state stamps (0: every sample); every sample is still computed, falm/indicators carries each one, falm/level and falm/alarm publish at once on a change [Hz] range [0, 1e+06]
    publish_rate_hz: 10.0
    # the rclpy executor of monitor_node: events (rclpy.experimental.EventsExecutor, far cheaper per message), single_threaded, or auto (events where rclpy has it) one of auto, events, single_threaded
    executor: auto
    # period of /diagnostics (also when held states whose wait ran out are decided while every input is silent) [s] range [0.01, 3600]
    diagnostics_period_s: 1.0
    # inputs silent this long make /diagnostics STALE [s] range (0, inf]
    stale_timeout_s: 1.0
    # sliding time window of ln||dX|| for alpha and beta (longer than the navigation error's wander, so the early warning can tell growth from it) [s] range [0.001, 1e+06]
    window_s: 10.0
    # order of the l_p norm of dX (1, 2, inf or any p >= 1) range [1, inf]
    p: 2.0
    # floor of ||dX|| before the logarithm (counted as 'floored') [dX units] range (0, 1000]
    eps: 1.0e-12
    # samples the window needs before indicators are valid range [3, 1e+06]
    min_samples: 10
    # |alpha| below this reads as 0, so rounding noise of a constant log norm (a floored or fixed dX) never counts as growth [1/s] range [0, 1000]
    alpha_resolution: 1.0e-07
    # floor of beta in j_risk and p_bound [1/s] range (0, 1e+06]
    beta_min: 1.0e-09
    # horizon H of the Chernoff bound p_bound [s] range (0, 1e+06]
    horizon_s: 1.0
    # speed floor of the velocity-normalised alpha_norm [m/s] range (0, 1e+06]
    v_min: 0.1
    # a gap between samples longer than this resets the window (inf: never) [s] range (0, inf]
    max_gap_s: 0.5
    # a state stamped at most this long before the previous one is late: dropped and counted (late_t); further back the window resets (bag loop, sim reset) [s] range [0, inf]
    late_tolerance_s: 0.5
    # samples closer in time than this to the previous one are duplicates [s] range (0, 1]
    min_dt_s: 1.0e-09
    # ||dX|| at or below this never alarms (tracking-noise gate) [dX units] range [0, 1e+09]
    amplitude_floor: 1.0
    # ||dX|| above this has diverged: alarm whatever the growth (0: divergence_factor times amplitude_floor) [dX units] range [0, 1e+09]
    amplitude_limit: 0.0
    # with amplitude_limit 0, the divergence limit in amplitude floors (with weights 1/tolerance: three tolerances); 0: no divergence alarm range [0, 1e+06]
    divergence_factor: 3.0
    # growth condition: alpha above this [1/s] range [-1e+06, 1e+06]
    alpha_threshold: 0.05
    # growth condition: p_bound above this range [0, 1]
    p_max: 0.5
    # which growth test the alarm applies one of alpha, p_bound, alpha_or_p_bound, alpha_and_p_bound
    growth_condition: alpha
    # the alarm condition must hold this long before the alarm is raised [s] range [0, 1e+06]
    hold_s: 0.2
    # the alarm clears once ||dX|| has been back within amplitude_floor and not growing this long (inf: latch) [s] range [0, inf]
    clear_s: 1.0
    # early warning: alpha more than this many standard errors of its window slope above 0 (0: no warning) range [0, 1000]
    warning_sigma: 4.0
    # early warning: only with ||dX|| above this (below amplitude_floor, so it warns first) [dX units] range [0, 1e+09]
    warning_floor: 0.25
    # optional floor on the navigation error's correlation time: the early warning's standard error counts the samples as at least this correlated (0: what the data show, noise_pool_s) [s] range [0, 1e+06]
    noise_corr_s: 0.0
    # the early warning learns the error's variance and correlation from the windows of about this long a past (0: each window alone; until then it assumes the most correlated error a window admits) [s] range [0, inf]
    noise_pool_s: 300.0
    # after a guidance phase change (phase_topic) nothing raises the alarm this long (its transient is not instability), nor warns unless the slope test does [s] range [0, 1e+06]
    phase_settle_s: 5.0
    # the settling after a phase change silences the divergence limit too (false: the limit applies through it, as one calibrated on nominal flight, gates included)
    phase_settle_divergence: true
    # while a phase change settles, ||dX|| above this alarms (the gates' own divergence limit: falm calibrate --phase-floors); 0: the settling silences the limit [dX units] range [0, 1e+09]
    phase_settle_limit: 0.0
    # amplitude floors of guidance phases of their own, 'name=floor, ...' (the std_msgs/String text of phase_topic); the divergence limit is divergence_factor times the phase's floor; other phases, and before the first phase message: amplitude_floor [dX units]
    phase_floors: ''
