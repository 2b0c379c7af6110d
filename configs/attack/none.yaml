# No attack: the clean state.
name: none
