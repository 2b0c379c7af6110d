# Scenario cologne8; see `mdrc scenarios`.
name: cologne8
# Share of trips turned into emergency vehicles (Cologne8 only); null = none.
emergency_share: null
