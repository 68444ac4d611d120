# The paper scenario (Ortega, Fang, Romero, section 3.4): one ROS 2 parameters file
# for every node. The nodes load it with --ros-args --params-file; the reference
# loop, the launcher and the sweeps read the same keys.
/**:
  ros__parameters:
    use_sim_time: true
    dt: 0.001            # control period [s]
    duration: 150.0      # simulated time [s]
    substeps: 10         # RK4 steps per control period
    vartheta: 100.0      # known tanh slope of the Coulomb friction model
    observers: [ii_observer, sm_observer]   # running observers (hot standby)

sim_clock:
  ros__parameters:
    real_time_factor: 0.0     # 0: as fast as possible
    recorder_window: 64       # ticks the recorder may lag behind; 0: do not wait for it
    stall_log: 10.0           # wall seconds on one tick before the clock says what it waits for

plant:
  ros__parameters:
    theta1: 0.4
    theta2: 1.0
    x1_0: 0.1
    x2_0: 0.5
    noise_model: paper        # paper: n = a*x1*U[-1,1]; gaussian: n = a*N(0,1)
    noise: 0.0                # amplitude a (paper noisy case: 3.0e-4)
    seed: 0

ii_observer:
  ros__parameters:
    k1: 1.0
    x2I_0: 0.0
    theta1I_0: 0.0
    theta2I_0: 0.0

sm_observer:
  ros__parameters:
    c1: 0.5
    c2: 25.0
    theta_bar: [0.2, 0.5]
    gamma_0: [500.0, 500.0]   # diagonal of Gamma(0)
    xh1_0: 0.0
    xh2_0: 0.1
    theta_hat_0: [-0.5, -9.306852821501208]   # the I&I values at xh2 = 0.1
    velocity_sign_source: true_state          # true_state (paper, C1) or estimate

ekf_observer:                 # not in the paper: the design most practitioners try first
  ros__parameters:
    q: [0.0, 1.0e-4, 1.0e-3, 1.0e-3]   # process noise per second for (x1, x2, theta1, theta2)
    r: 3.0e-8                 # measurement variance: (3e-4)^2/3, the paper noise at x1 = 1
    p0: [1.0e-6, 1.0, 1.0, 1.0]        # diagonal of P(0)
    xh2_0: 0.0
    theta_hat_0: [0.0, 0.0]

controller:
  ros__parameters:
    alpha1: 0.49
    alpha2: 1.4
    active_observer: ii_observer
    swap_schedule: ''         # e.g. '60.0:sm_observer, 100.0:ii_observer'
    reference: paper          # paper, constant or sines
    reference_value: 1.0      # constant value, or offset of the sines
    sines_amplitudes: [0.5, 0.3]
    sines_frequencies: [0.5, 1.3]

recorder:
  ros__parameters:
    bag: ''                   # output directory (must not exist)
    run_file: ''              # run description stored in the bag (set by the launcher)
    progress_file: ''         # last recorded tick, for the launcher's progress line
