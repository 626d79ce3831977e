# Reconstructed Molina ITB model-3 (lithium-ion variant): motor, gear train, shafts, vehicle, battery.
# The paper (IEEE Access 2019) does not print the physical constants; see ibev_plant/MODELS.md
# and shared/research/paper-consistency.md. Every value is tagged:
#   printed = stated in the paper; derived = computed from printed numbers (formula in source);
#   assumed = chosen by us (reason given). Nothing here is tuned to match Table 2.
#   range: [lo, hi] + range_reason on an assumed value = its plausible span, what
#   `ibev-reproduce --ensemble` samples (docs/reproduction.md).
name: molina_itb3_liion
description: >-
  Small four-wheel EV of the Molina ITB class, 3 x 24 V / 100 Ah lithium-ion in series (72 V),
  BLDC motor k_t = 0.078 N*m/A, overall ratio 5.28 (3000 rpm at 60 km/h).
battery_kind: liion
inverter_model:
  value: power_balance
  tag: assumed
  reason: >-
    ideal averaged inverter, V_b i_b = V_m i_m (i_b = K_c u_c i_m unclipped). The paper's (17)
    i_b = i_m makes the battery deliver V_b i_m while the motor receives V_m i_m (3x more at
    cruise); 'paper_17' selects (17) and books the difference as an inverter mismatch term.
motor:
  k_t_nm_per_a: {value: 0.078, tag: printed, source: "SMT-1 torque row C = [0 0.078] (13)"}
  k_e_vs_per_rad: {value: 0.078, tag: derived, source: "k_e = k_t in SI units (BLDC power balance)"}
  r_m_ohm: {value: 0.01241, tag: derived, source: "SMK-1 a22 = -R_m/L_m = -3.65 with L_m = 3.400 mH"}
  l_m_h: {value: 0.0034, tag: derived, source: "294.1 = 1/L_m (SMK-2 B, IMT torque rows)"}
  j_m_kgm2: {value: 0.02, tag: assumed, reason: "rotor + gearbox input of a 5-10 kW BLDC motor", range: [0.01, 0.04], range_reason: "rotor plus gearbox input of 5-15 kW traction motors: half to twice the chosen value"}
  b_m_nms_per_rad: {value: 0.001, tag: assumed, reason: "bearing/windage, 0.3 N*m at 3000 rpm", range: [0.0005, 0.003], range_reason: "bearing and windage drag of 0.15-0.9 N*m at 3000 rpm"}
  k_c: {value: 1.0, tag: assumed, reason: "ideal PWM: V_m = V_b u_c at full duty (18)"}
  i_max_a: {value: 700.0, tag: assumed, reason: "72 V low-speed-EV controllers limit 500-700 A; 0-60 km/h in 15 s needs the top of that range"}
  i_regen_max_a: {value: 300.0, tag: assumed, reason: "controller regen current limit, below the motoring limit"}
  tau_current_loop_s: {value: 0.02, tag: assumed, reason: "drive current-limit loop time constant; the limiter approaches a bound exponentially so it never overshoots"}
  p_max_w: {value: 12450.0, tag: assumed, reason: "peak (short-time) motoring shaft power of a quadricycle traction drive of this torque class, the Renault Twizy 80 (induction motor, flux-vector control, low-voltage pack): 57 N*m and 13 kW (17 hp) peak; scaled to this drive's k_t i_max_a = 54.6 N*m at the rating's base speed 13000/57 = 228.1 rad/s (2178 rpm): 54.6 x 228.1 = 12.45 kW. Chosen from the rating before any drive-quality measurement; the rating's torque is the nearest found to this drive's", source: "13 kW / 57 N*m: https://www.paperblog.fr/6346056/la-twizzy-renault-sport-f1/ and https://moteurnature.com/26948-le-twizy-dope-a-la-sauce-f1 ('17 ch (13 kW)', '57 Nm'); the powertrain table of http://enop.vn/?p=269 prints 57 N*m / 12 kW, https://automobile-propre.com (Zero EV Twizy article) 12.5 kW"}
  p_cont_w: {value: 7660.0, tag: assumed, reason: "continuous rating of the same drive, 8 kW, scaled like p_max_w (x 54.6/57); recorded only: the model has no thermal state, so it does not limit anything", source: "8 kW: https://www.omnifurgone.it/reviews/271602/renault-twizy-cargo-perch-comprarlo-e-perch-no/ (Twizy Cargo 80); 8.5 kW: http://carbestplace.fr/kilometrage-de-la-voiture-electrique-plus-de-100-000-kilometres-en-renault-twizy/"}
  n_max_rpm: {value: 7500.0, tag: assumed, reason: "maximum motor speed of the same rated drive, taken unscaled (a rotor rating, not a torque one); 150 km/h with this vehicle's ratio, so WLTC 3b (131.3 km/h) does not reach it", source: "http://enop.vn/?p=269 (Twizy 80 powertrain table: max. speed 7500 rpm) and https://www.paperblog.fr/6346056/la-twizzy-renault-sport-f1/ ('7 500 tr/min sur la Twizy de serie')"}
  n_taper_rpm: {value: 150.0, tag: assumed, reason: "the speed limiter ramps the motoring current to zero over the last 2 % below n_max_rpm: at the 200 A the power limit leaves there the slope is about 1 N*m per rad/s, a 2 s time constant with this vehicle's inertia, so the speed settles at the limit without cycling"}
gear:
  n_g: {value: 1.3195, tag: assumed, reason: "gearbox ratio; with n_t = 4.0 and r_w = 0.28 m the overall 5.278 gives 3000 rpm at 60 km/h (printed fact)"}
  n_t: {value: 4.0, tag: assumed, reason: "final-drive ratio typical of small EVs"}
  j_t_kgm2: {value: 0.1, tag: assumed, reason: "propeller-shaft flange, pinion and differential at propeller speed", range: [0.05, 0.2], range_reason: "final drives of small cars: half to twice the chosen value"}
  b_t_nms_per_rad: {value: 0.002, tag: assumed, reason: "final-drive bearing friction", range: [0.001, 0.005], range_reason: "final-drive bearing friction is not measured for this car: half to 2.5 times the chosen value"}
  j_w_kgm2: {value: 3.2, tag: assumed, reason: "four 13-inch wheels with tyres, 0.8 kg*m^2 each", range: [2.4, 4.0], range_reason: "0.6-1.0 kg*m^2 per 13-14-inch wheel with tyre"}
  b_w_nms_per_rad: {value: 0.05, tag: assumed, reason: "wheel-bearing viscous friction", range: [0.025, 0.1], range_reason: "wheel-bearing viscous friction is not measured for this car: half to twice the chosen value"}
shaft:
  k_ps_nm_per_rad: {value: 1000.0, tag: assumed, reason: "soft propeller shaft; the paper's printed shaft entries are mutually inconsistent (paper-consistency.md); keeps the torsional mode near 30 Hz", range: [500.0, 2000.0], range_reason: "propeller-shaft mode from about 21 to 42 Hz (sqrt of the stiffness); at the top RK4's h*|lambda| is 1.4, inside its stability limit 2.8"}
  b_ps_nms_per_rad: {value: 2.0, tag: assumed, reason: "damping ratio about 0.2 of the propeller-shaft mode", range: [1.0, 4.0], range_reason: "damping ratio about 0.1-0.4 of the propeller-shaft mode"}
  k_ds_nm_per_rad: {value: 5000.0, tag: assumed, reason: "drive shafts, driveline shuffle mode near 10 Hz", range: [2500.0, 10000.0], range_reason: "driveline shuffle mode from about 7 to 14 Hz, the span of passenger-car drivelines"}
  b_ds_nms_per_rad: {value: 33.0, tag: assumed, reason: "damping ratio about 0.2 of the shuffle mode", range: [16.0, 66.0], range_reason: "damping ratio about 0.1-0.4 of the shuffle mode"}
vehicle:
  m_v_kg: {value: 700.0, tag: assumed, reason: "small EV of the Molina class with driver; paper prints no mass", range: [600.0, 850.0], range_reason: "Molina-class small EVs with one driver (600) up to two occupants and luggage (850)"}
  r_w_m: {value: 0.28, tag: assumed, reason: "13-inch wheel with tyre"}
  c_d: {value: 0.35, tag: assumed, reason: "small hatchback; C_d*A_f = 0.70 m^2 (paper-consistency.md)", range: [0.30, 0.40], range_reason: "drag coefficients of small hatchbacks and city EVs"}
  a_f_m2: {value: 2.0, tag: assumed, reason: "frontal area of a small car", range: [1.8, 2.2], range_reason: "frontal areas of small cars"}
  rho_air_kgpm3: {value: 1.2, tag: assumed, reason: "air at about 20 degC, sea level"}
  c_rr: {value: 0.013, tag: assumed, reason: "passenger tyres on asphalt", range: [0.008, 0.015], range_reason: "low-rolling-resistance EV tyres (0.008) to ordinary passenger tyres on asphalt (0.015)"}
  g_mps2: {value: 9.81, tag: assumed, reason: "standard gravity"}
  k_tk: {value: 0.0, tag: assumed, reason: "straight road by default (curvature force off)"}
  r_curve_m: {value: 1000.0, tag: assumed, reason: "curvature distance; unused while k_tk = 0"}
  v_eps_mps: {value: 0.1, tag: assumed, reason: "smoothing of sign(v) for rolling, curvature and brake forces near standstill"}
  t_brake_max_nm: {value: 2000.0, tag: assumed, reason: "friction brake at the wheels, about 0.7 g for this mass"}
battery:
  v_nominal_v: {value: 72.0, tag: printed, source: "3 x 24 V in series"}
  capacity_ah: {value: 100.0, tag: printed, source: "100 Ah modules"}
  a0_v: {value: 66.0, tag: assumed, reason: "linear OCV fit, 72 V at mid SOC, +-6 V over the range"}
  a1_v: {value: 78.0, tag: assumed, reason: "linear OCV fit, 72 V at mid SOC, +-6 V over the range"}
  r_d_ohm: {value: 0.015, tag: assumed, reason: "24 cells of about 0.6 mOhm (100 Ah class)", range: [0.008, 0.03], range_reason: "24 cells of 0.33-1.25 mOhm: new to aged 100 Ah-class cells"}
  r_t1_ohm: {value: 0.001, tag: derived, source: "printed operating point V_c1 = 0.15 V at i_b = i_m = 148 A, branch settled (tau << 15 s)"}
  c_t1_f: {value: 3436.4, tag: derived, source: "printed a_c4 = -1/(R_t1 C_t1) = -0.291 /s"}
  r_t2_ohm: {value: 0.001, tag: derived, source: "printed operating point V_c2 = 0.15 V at 148 A"}
  c_t2_f: {value: 3436.4, tag: derived, source: "printed a_c5 = -1/(R_t2 C_t2) = -0.291 /s (the printed branches are identical)"}
  soc_initial_frac: {value: 1.0, tag: derived, source: "printed operating point SOC_n = 99.96 % after the 15 s test (start full)"}
  charge:
    i_charge_max_a: {value: 100.0, tag: assumed, reason: "1C regenerative charge limit", range: [50.0, 150.0], range_reason: "regenerative charge acceptance of 100 Ah lithium-ion packs, 0.5C to 1.5C"}
    v_charge_max_v: {value: 84.0, tag: assumed, reason: "3.5 V per cell x 24"}
    v_taper_v: {value: 1.0, tag: assumed, reason: "linear taper of the charge limit below the voltage limit"}
    soc_charge_max_frac: {value: 1.0, tag: assumed, reason: "no charge at full"}
    soc_taper_frac: {value: 0.01, tag: assumed, reason: "charge limit tapers to zero over the last 1 % of SOC"}
integration:
  substep_rigid_s: {value: 0.01, tag: assumed, reason: "RK4 sub-step (one per 10 ms control step); halving it changes the flat-profile battery energy by about 1e-8 relative (test_integration, MODELS.md)"}
  substep_flexible_s: {value: 0.005, tag: assumed, reason: "RK4 sub-step, h*|lambda| = 1.0 for the 200 rad/s propeller-shaft mode (RK4 stable to 2.8); halving it changes the flat-profile battery energy by about 1e-9 relative"}
