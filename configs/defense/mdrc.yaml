# MDRC state recovery in front of the controller.
name: mdrc
# A shipped model's training city (mdrc_rl/transforms/checkpoints/mdrc__<city>.pt) or a path.
model: jinan_2
# from_attack: the configured attack's noise std; estimate: estimated every step; or a number.
noise_std: from_attack
# auto: inpaint untrusted channels, denoise unless noise_std is 0; or denoise, inpaint, both.
mode: auto
steps: 4            # strided DDIM steps of the partial denoising
repaint_steps: 10   # strided reverse steps of RePaint, from T
resamples: 2        # RePaint's U
eta: 0.0            # 0: deterministic DDIM
repaint_eta: 1.0
ensemble: 1         # samples averaged per recovery (batched)
when: always        # or flagged: only intersections whose sensor mask flags a channel
