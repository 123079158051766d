# forestsim sweep forestsim/configs/sweep_example.yaml --out runs/sweep_example
# The exploration (entropy) schedule × seeds: PPO's Gaussian log σ fixed at -0.5, or annealed
# linearly -0.5 -> -1.5 over the run (TrainConfig.log_std_schedule), two seeds each; a budget
# small enough for two cores (4 trials ≈ 3.5 min, two at a time). One run here: fixed σ 92 % and
# 81 % held-out (100 forests), the annealed σ 0 % at every evaluation, stopped by ASHA.
config: null                 # base: forestsim/configs/ppo.yaml
set:
  - total_timesteps=16384
  - n_envs=16
  - n_steps=128
  - batch_size=256
  - n_epochs=4
  - eval_every=4096
  - eval_episodes=20
  - checkpoint_every=8192
  - progress_bar=false
grid:
  log_std_schedule: [[-0.5, -0.5], [-0.5, -1.5]]
seeds: [1, 2]
asha: {grace_evals: 2, reduction_factor: 2}  # stop the worse half after 2 evaluations
held_out_episodes: 100
held_out_seed: 777
cpus_per_trial: 1
