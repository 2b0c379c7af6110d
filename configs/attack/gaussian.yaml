# s + scale * N(0, 1) on every existing channel.
name: gaussian
scale: 3.5
