name: max_pressure
