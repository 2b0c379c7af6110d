# `mdrc train-recovery`: single-city training of the MDRC denoiser (the paper's settings).
# Override any value on the command line, e.g. `epochs=10 logger=csv`.
# Offline data: collected first with `collect_controller` unless `data` names a file.
defaults:
  - scenario: jinan_2   # the city whose offline data trains the model
  - _self_

collect_controller: advanced_max_pressure
collect_seeds: [0]
# null: runs/trajectories/<scenario>.pt (collected when missing)
data: null
epochs: 90
batch_size: 16
lr: 0.0003
ema_decay: 0.995
buffer_per_intersection: 240   # decisions per intersection (one 3,600 s episode)
history: 4                     # condition states
window: 6                      # future steps of the non-Markovian loss
schedule: paper                # paper, linear or cosine
diffusion_steps: 100
embed_dim: 64
hidden_dim: 256
attention_dim: 64
heads: 4
seed: 0
out_dir: runs/recovery
logger: wandb                  # offline unless WANDB_MODE=online; csv or none also work
progress: true
# Copy the trained model into the package's shipped checkpoints when done.
ship: false
