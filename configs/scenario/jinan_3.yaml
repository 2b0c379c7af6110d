# Scenario jinan_3; see `mdrc scenarios`.
name: jinan_3
# Share of trips turned into emergency vehicles (Cologne8 only); null = none.
emergency_share: null
