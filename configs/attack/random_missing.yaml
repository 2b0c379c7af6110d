# Channels drop out independently at every decision ("random missing").
name: random_missing
rate: 0.125
