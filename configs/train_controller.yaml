# `mdrc train-controller`: DQN training of a learned controller (the paper's settings).
# Override any value on the command line, e.g. `rounds=10 logger=csv`.
defaults:
  - scenario: jinan_1
  - controller: advanced_mplight   # or advanced_colight
  - _self_

rounds: 80
seed: 0
gamma: 0.8
lr: 0.001
batch_size: 20           # decisions (whole-network transitions) per gradient step
buffer_size: 12000       # replay capacity in intersection transitions
updates_per_round: 400      # gradient steps per round; 100 left CoLight far behind (see docs)
target_update_rounds: 5
eps_init: 0.8
eps_decay: 0.95
eps_min: 0.2
episode_seconds: null    # null: the scenario's 3600 s
out_dir: runs/controllers
logger: wandb            # offline unless WANDB_MODE=online; csv or none also work
progress: true
# Copy the trained controller into the package's shipped checkpoints when done.
ship: false
