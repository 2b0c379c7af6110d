# Scenario grid2x2; see `mdrc scenarios`.
name: grid2x2
# Share of trips turned into emergency vehicles (Cologne8 only); null = none.
emergency_share: null
