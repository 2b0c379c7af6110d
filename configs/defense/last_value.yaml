# Baseline: untrusted channels hold their last trusted value.
name: last_value
