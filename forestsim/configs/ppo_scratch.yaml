# Unshielded PPO from scratch (forestsim train --config forestsim/configs/ppo_scratch.yaml):
# the paper's method and networks, no shield in the loop. Every key is a field of
# forestsim.learn.train.TrainConfig; the levers that mattered, each measured, are in
# docs/training.md ("PPO from scratch, unshielded").
total_timesteps: 8000000   # agent decisions at 10 Hz, all envs together
n_envs: 32
n_steps: 128               # per env per update -> 4096 decisions per PPO update
batch_size: 512
n_epochs: 10
learning_rate: 0.0003
gamma: 0.99                # 10 Hz decisions -> ~10 s horizon
gae_lambda: 0.95
clip_range: 0.2
target_kl: 0.03            # stop an update's epochs early: larger steps undid what was learnt
ent_coef: 0.0
vf_coef: 0.5
max_grad_norm: 0.5
log_std_init: -1.0
log_std_schedule: [-1.0, -2.0]  # σ 0.37 -> 0.14 over the run: a learned σ collapses
init_action: [0.6, 0.0]    # the actor starts flying forward: at rest it learns to hover (0 %)
features: proximity        # each beam's max(0, 1 - r / 4 m) beside the raw observation
proximity_reach_m: 4.0
pi_layers: [128, 128]      # the paper's networks
vf_layers: [256, 256]
activation: relu
normalize_reward: true
seed: 1
torch_threads: 1
sim_threads: false
eval_every: 250000
eval_episodes: 100
eval_seed: 12345
checkpoint_every: 250000
tensorboard: false
progress_bar: true
world:
  action_repeat: 5         # one decision per LiDAR revolution (10 Hz), like the daemon
  sensor:                  # RPLIDAR-like realism, as configs/ppo.yaml
    noise_std_m: 0.02
    dropout_prob: 0.02
    angle_jitter_deg: 0.3
    random_phase: true
    per_rev_timing: true
    mount_yaw_error_deg: 1.0
  drone:
    velocity_tau_s: 0.15
  observe_velocity: true
  critic_state: true       # the critic also sees the nearest trees, course and time (not the actor)
  task:
    reward_collision: -100.0  # the paper's -1.5 is cheaper than slowing down
    near_tree_m: 1.0
    reward_near_tree: -1.0    # per physics step, × (1 - clearance / 1 m)
    near_tree_graded: true
  shield: null
