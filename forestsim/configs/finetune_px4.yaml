# PPO fine-tuning of a DAgger student on the vehicle fitted to PX4 SITL, with PX4's estimate error
# flown, anchored to the student (forestsim train --config THIS --set init_from=RUN/best.zip).
# Every key is a field of forestsim.learn.train.TrainConfig; docs/training.md has the figures.
init_from: null            # the student: a run's best.zip (actor and critic), or P.onnx#MEMBER
anchor_coef: 0.1           # pull towards the student's mean action (forestsim.learn.anchor)
learning_rate: 0.0002
total_timesteps: 1160000   # agent decisions at 10 Hz (≈ 15 min on a quiet machine)
log_std_init: -1.6         # a fresh policy's σ ≈ 0.2 (a .zip's student brings its own)
eval_every: 100000
eval_episodes: 100
checkpoint_every: 100000
# The world: forest_v5's (forestsim.runs.world_for), on the PX4-fitted vehicle of
# forestsim.modelcard (px4 model, lag 0.4 s, <= 80 ms delay, the px4_matched estimate flown),
# with the shield in the loop, the critic's privileged state, and a reward that does not pay
# for near misses: a collision costs 300 (7.5 s of full-speed progress), every 20 ms within
# 0.5 m of bark 0.5.
world:
  action_repeat: 5
  close_gaps_m: 0.6
  close_gaps_window_deg: 45.0
  critic_state: true
  drone:
    drone_radius_m: 0.2
    dt_s: 0.02
    max_acc_m_s2: 1.2
    max_action_delay_steps: 4
    max_speed_m_s: 1.0
    vehicle: px4
    velocity_tau_range_s: null
    velocity_tau_s: 0.4
  estimate:
    flown: true
    heading_drift_deg_per_sqrt_s: 0.0
    heading_error_std_deg: 4.5
    velocity_bias_std_m_s: 0.0
    velocity_delay_s: 0.04
    velocity_error_tau_s: 1.22
    velocity_noise_lateral_scale: 2.34
    velocity_noise_std_m_s: 0.061
  forest:
    branch_length_m:
    - 0.3
    - 1.2
    branch_prob: 0.0
    branch_radius_m:
    - 0.01
    - 0.03
    cell_size_m: 16.0
    clear_zone_m: 2.5
    cluster_prob: 0.0
    max_tries: 1000
    shrub_density_per_m2: 6.0
    shrub_radius_m:
    - 0.3
    - 1.0
    shrubs_per_cell:
    - 0
    - 0
    terrain_grade: 0.0
    terrain_undulation_m: 0.0
    terrain_wavelength_m: 20.0
    tree_min_gap_m: 0.5
    tree_radius_m:
    - 0.15
    - 0.55
    trees_per_cell:
    - 30
    - 60
    trunk_irregularity: 0.0
    trunk_lean_deg: 0.0
    twig_radius_m:
    - 0.01
    - 0.03
  observe_velocity: true
  sensor:
    altitude_m: 2.0
    angle_jitter_deg: 0.3
    dropout_prob: 0.02
    ground_returns: false
    mount_yaw_error_deg: 1.0
    noise_std_m: 0.02
    per_rev_timing: true
    random_phase: true
    range_max_m: 16.0
    range_min_m: 0.15
    return_ground_full_m: 4.0
    return_model: false
    return_prob_at_max: 0.5
    return_range_full_m: 8.0
    return_width_full_deg: 1.0
    samples_per_rev: 360
    scan_period_s: 0.1
    tilt_from_acceleration: false
  shield: {}
  task:
    corridor_half_width_m: 16.0
    goal_x_m: 30.0
    max_time_s: 90.0
    near_tree_m: 0.5
    reward_backward_factor: 3.0
    reward_collision: -300.0
    reward_near_tree: -0.5
    reward_off_centre: -0.1
    reward_speed: 0.8
    x_min_m: -16.0
