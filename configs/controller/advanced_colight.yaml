name: advanced_colight
