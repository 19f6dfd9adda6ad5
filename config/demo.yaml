# falm_monitor settings for the lunar-descent demo (`falm demo`): the topics the
# simulator writes, and weights that make ||dX|| = 1 mean "at tracking tolerance"
# (10 m in position, 1 m/s in velocity), and eps at the navigation resolution
# (||dX|| = 0.2: 2 m, 0.2 m/s): below it dX carries no growth information, and
# the logarithm of a vanishing error must not read as instability. Everything
# not set here keeps the default of config/monitor.yaml.
/**:
  ros__parameters:
    state_topic: /lander/state
    reference_topic: /lander/reference
    components: [position, velocity]
    weights: [0.1, 1.0]
    eps: 0.2
    window_s: 5.0
    amplitude_floor: 1.0
    alpha_threshold: 0.05
    hold_s: 2.0
    clear_s: 10.0
    horizon_s: 10.0
    v_min: 1.0
    max_gap_s: 1.0
    # the tracking error decorrelates over 1 / (zeta w) = 16 s in braking, 2 s in the
    # terminal phase (sim.py): longer than the 5 s window in braking, so the warning's
    # standard error is floored at an AR(1) error of 10 s (it is measured on top)
    noise_corr_s: 10.0
    # calibrated on 200 runs of nominal flight (nominal and benign-transient draws of
    # campaign seed 1's calibration stream, never scored) for 1 false warning per 100
    # descents: falm_monitor.campaign.evaluate.calibrate_warning, doc/campaign.md
    warning_sigma: 8.75
    # the guidance phase topic: a gain step at the gate is a transient, not instability
    phase_topic: /lander/phase
