name: advanced_mplight
