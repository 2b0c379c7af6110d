# Scenario jinan_2; see `mdrc scenarios`.
name: jinan_2
# Share of trips turned into emergency vehicles (Cologne8 only); null = none.
emergency_share: null
