# Baseline: a scalar Kalman filter per channel (random walk); process variance from the
# recovery model's training data, noise variance from the attack.
name: kalman
model: jinan_2
noise_std: from_attack
