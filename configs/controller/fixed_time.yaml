name: fixed_time
