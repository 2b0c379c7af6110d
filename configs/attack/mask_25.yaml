# Directional sensors fail: [W] is the 25% mask, [W, E] the 50% mask.
name: sensor_failure
directions: [W]
