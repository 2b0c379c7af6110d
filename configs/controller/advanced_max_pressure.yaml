name: advanced_max_pressure
