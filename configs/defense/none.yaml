# No defense: the controller sees what the sensors (or the attacker) deliver.
name: none
