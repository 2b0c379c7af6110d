# All sensors of round(rate * N) random intersections fail ("kriging missing").
name: intersection_failure
rate: 0.125
# episode: the same intersections all episode; step: new ones every decision.
resample: episode
