# Scenario newyork_1; see `mdrc scenarios`.
name: newyork_1
# Share of trips turned into emergency vehicles (Cologne8 only); null = none.
emergency_share: null
