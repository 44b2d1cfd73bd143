# The 12-speed truck AMT of shared/MODEL.md "The clutch and the gearbox", on Table 1's other values.
# splitter {1.27, 1.0} x main {2.70, 1.63, 1.0} x range {4.35, 1.0}, gear 1 first: totals i1·i2·i3
# 14.92, 11.75, 9.00, 7.09, 5.52, 4.35, 3.43, 2.70, 2.07, 1.63, 1.27, 1.00 (each within 0.5 % of the
# typical 14.94 ... 1.00); a 1300 N·m friction clutch with its 0.1 kg·m² disc. Run with model 'series'.
# Shaft damping: k_u = 2500 N·m·s/rad per half-shaft branch (the other dampers 0) gives the shuffle
# mode (clutch locked) a damping ratio of 0.043 in 1st (1.61 Hz), 0.087 in 7th (3.91 Hz) and 0.092 in
# 12th (8.4 Hz), the most 0.12 in 10th (`truck-drivetrain modes --model series --config
# config/amt12.yaml --gear N`; docs/drivetrain.md has the table). A viscous damper's ratio grows with
# the mode's frequency, so one value cannot give one ratio in every gear.
/**:
  ros__parameters:
    c_s: 14300.0            # N·m/rad; clutch torsional stiffness
    c_d: .inf               # N·m/rad; clutch-to-gearbox shaft stiffness (not in the paper; .inf = rigid)
    c1: 500000.0            # N·m/rad; gearbox shaft stiffness (q4-q5)
    c2: 693000.0            # N·m/rad; propeller shaft stiffness (q6-q7)
    c3: 500000.0            # N·m/rad; final drive shaft stiffness (q8-q9)
    c_t: 3200000.0          # N·m/rad; tyre tangential stiffness (eq 9)
    c_o: 250000.0           # N·m/rad; drive (half) shaft stiffness (eq 9)
    c34: 5000.0             # N·m/rad (as printed); tooth stiffness, gear pair 3-4 (paper model)
    c56: 5000.0             # N·m/rad (as printed); tooth stiffness, gear pair 5-6 (paper model)
    c78: 5000.0             # N·m/rad (as printed); tooth stiffness, gear pair 7-8 (paper model)
    c910: 5000.0            # N·m/rad (as printed); tooth stiffness, gear pair 9-10 (paper model)
    k34: 6000.0             # N·m·s/rad (as printed); tooth/oil damping, gear pair 3-4 (paper model)
    k56: 6000.0             # N·m·s/rad (as printed); tooth/oil damping, gear pair 5-6 (paper model)
    k78: 7000.0             # N·m·s/rad (as printed); tooth/oil damping, gear pair 7-8 (paper model)
    k910: 7000.0            # N·m·s/rad (as printed); tooth/oil damping, gear pair 9-10 (paper model)
    I_z: 3.73               # kg·m²; flywheel inertia (printed as "z")
    I_t: 18.5               # kg·m²; inertia of one wheel (printed as "I_p")
    I3: 2.5                 # kg·m²; gear 3 inertia
    I4: 4.0                 # kg·m²; gear 4 inertia
    I5: 4.0                 # kg·m²; gear 5 inertia
    I6: 2.5                 # kg·m²; gear 6 inertia
    I7: 2.5                 # kg·m²; gear 7 inertia
    I8: 4.0                 # kg·m²; gear 8 inertia
    I9: 2.5                 # kg·m²; gear 9 inertia
    I10: 2.5                # kg·m²; inertia of each of the two gears 10 (not in the paper; = I9)
    i1: 4.5                 # -; gear ratio, first gearbox pair (3-4)
    i2: 4.5                 # -; gear ratio, second gearbox pair (5-6)
    i3: 3.0                 # -; gear ratio, final drive pair (7-8)
    i4: 2.0                 # -; gear ratio, final drive pair (9-10)
    r4: 0.15                # m; radius of gear 4
    r6: 0.3                 # m; radius of gear 6
    r8: 0.15                # m; radius of gear 8
    r10: 0.3                # m; radius of gear 10
    r_d: 0.5                # m; dynamic radius of the drive wheels (not in the paper)
    m: 18895.0              # kg; vehicle mass
    M_emin: 150.0           # N·m; engine torque, low level of the paper pulse
    M_emax: 825.0           # N·m; engine torque, high level of the paper pulse
    eta_u: 0.88             # -; overall transmission efficiency
    f: 0.01                 # -; rolling resistance coefficient
    g: 9.81                 # m/s²; gravitational acceleration
    KA: 0.75                # N·s²/m²; aerodynamic drag coefficient times frontal area
    alpha: 0.0              # rad; road inclination (uphill positive)
    k_mesh: 400000000.0     # N/m; gear mesh stiffness, every mesh (series model only)
    zeta_mesh: 0.05         # -; gear mesh damping ratio (series model only)
    v_eps: 0.01             # m/s; rolling resistance smoothing speed (series model only)
    k_s: 0.0                # N·m·s/rad; clutch damping (not in the paper; 0)
    k1: 0.0                 # N·m·s/rad; gearbox shaft damping (not in the paper; 0)
    k2: 0.0                 # N·m·s/rad; propeller shaft damping (not in the paper; 0)
    k3: 0.0                 # N·m·s/rad; final drive shaft damping (not in the paper; 0)
    k_u: 2500.0  # N·m·s/rad; half-shaft/tyre damping per branch (not in the paper; 0)
    # -- the HIL plant (shared/MODEL.md "The HIL plant"; model 'series' only; every one off by default) --
    backlash: 0.0           # rad; total free play 2α of the driveline, at the half shafts (0 = none)
    engine_lag: 0.0         # s; engine torque first-order time constant τ_e (0 = none)
    engine_delay: 0.0       # s; engine torque transport delay T_d, a whole number of steps (0 = none)
    engine_speed_rpm: []    # rpm; engine map: flywheel speeds, strictly increasing ([] = no map)
    engine_full_load_nm: [] # N·m; engine map: full-load torque at each speed
    engine_drag_nm: []      # N·m; engine map: drag (closed-throttle) torque at each speed, <= full load
    wheel_speed_teeth: 0    # teeth/rev; toothed-wheel sensor on the wheel (0 = the true speed)
    engine_speed_teeth: 0   # teeth/rev; toothed-wheel sensor on the flywheel (0 = the true speed)
    sensor_noise_rad_s: 0.0 # rad/s; std of white noise on each measured speed
    accel_noise: 0.0        # m/s²; std of white noise on the measured acceleration
    seed: 0                 # -; seed of the sensor noise generator
    sensor_delay: 0.0       # s; sensor delay, a whole number of publish periods
    sensors: false          # -; publish and record sensors/speeds and sensors/acceleration
    # -- the clutch and the gearbox (shared/MODEL.md "The clutch and the gearbox"; 'series' only; off by default) --
    clutch_torque_nm: 1300.0  # N·m; friction clutch capacity (kinetic, at full engagement; 0 = none, a rigid connection)
    clutch_disc_inertia: 0.1 # kg·m²; the clutch disc's friction ring (a coordinate of its own when clutch_torque_nm > 0)
    clutch_peak: 1.25       # -; static over kinetic friction of the clutch (>= 1)
    clutch_mu_slope: 0.0    # 1/(rad/s); slip dependence of the clutch friction, φ = max(0, 1 + slope·|Δω|) (< 0: judder)
    clutch_lag: 0.05        # s; clutch actuator first-order time constant (0 = none)
    gearbox_i1: [1.27, 1.0, 1.27, 1.0, 1.27, 1.0, 1.27, 1.0, 1.27, 1.0, 1.27, 1.0]  # -; splitter ratio (gears 3-4) of each forward gear, gear 1 first ([] = the fixed i1)
    gearbox_i2: [2.7, 2.7, 1.63, 1.63, 1.0, 1.0, 2.7, 2.7, 1.63, 1.63, 1.0, 1.0]  # -; main box ratio (gears 5-6) of each forward gear ([] = the fixed i2)
    gearbox_i3: [4.35, 4.35, 4.35, 4.35, 4.35, 4.35, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]  # -; range ratio (gears 7-8) of each forward gear ([] = the fixed i3)
    gear: 1                 # -; the gear engaged at the start, 0 (neutral) ... n (1 without tables)
    shift_release_torque: 50.0 # N·m; a changing stage disengages once the torque at its input is below this
    sync_torque_nm: 400.0   # N·m; synchroniser capacity, at the stage input
    sync_tolerance: 0.5     # rad/s; a stage engages once its slip (at its input) is within this
    # a truck's service brake gives about 40 kN at the tyres (2 m/s² on 18.9 t): 40 kN × r_d 0.5 m = 20 000 N·m;
    # off here until the node starts the brake input released and the locked runners skip it (docs/drivetrain.md)
    brake_torque_nm: 0.0    # N·m; service brake capacity at the wheels at full brake input (0 = none)
