# PPO training of the shipped forest policy (forestsim train). Every key is a field of
# forestsim.learn.train.TrainConfig; override any with --set key=value (world.* reaches into
# forestsim.sim.config.WorldConfig, e.g. --set world.task.goal_x_m=48).
total_timesteps: 2000000   # agent decisions at 10 Hz, all envs together (≈ 20 min here)
n_envs: 32
n_steps: 128               # per env per update -> 4096 decisions per PPO update
batch_size: 512
n_epochs: 10
learning_rate: 0.0003
gamma: 0.99                # 10 Hz decisions -> ~10 s horizon
gae_lambda: 0.95
clip_range: 0.2
ent_coef: 0.0
vf_coef: 0.5
max_grad_norm: 0.5
log_std_init: -0.5
pi_layers: [128, 128]      # the paper's networks
vf_layers: [256, 256]
activation: relu
normalize_reward: true     # VecNormalize on rewards only; the policy sees raw observations
seed: 1
torch_threads: 1
sim_threads: false       # true: the simulator's world loop on numba's threads too (benchmarks/bench_forestsim.py)
eval_every: 100000
eval_episodes: 100
eval_seed: 12345
checkpoint_every: 250000
tensorboard: false
progress_bar: true
world:
  action_repeat: 5         # one decision per LiDAR revolution (10 Hz), like the daemon
  sensor:                  # RPLIDAR-like realism (forestsim.sim.config.realistic_sensor)
    noise_std_m: 0.02
    dropout_prob: 0.02
    angle_jitter_deg: 0.3
    random_phase: true
    per_rev_timing: true
    mount_yaw_error_deg: 1.0
  drone:
    velocity_tau_s: 0.15   # PX4-like velocity tracking lag
  observe_velocity: true   # the measured body velocity as two extra inputs (PX4's estimate)
  # Shielded PPO: actions pass the velocity shield (forestsim.sim.shield) in the loop, and the
  # export puts it in the ONNX graph. Without it PPO reached only 20-30 % in 0.8 M
  # decisions; with it 92.3 % over 1000 held-out forests after 2 M decisions (20 min).
  shield: {}
