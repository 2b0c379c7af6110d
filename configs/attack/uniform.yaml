# s + scale * U(-1, 1) on every existing channel.
name: uniform
scale: 3.5
