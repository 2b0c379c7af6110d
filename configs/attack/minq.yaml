# Minimal clean Q-value of the action taken within |delta| <= scale.
name: minq
scale: 3.5
# Candidates evaluated per decision (the query budget), spent over this many rounds.
queries: 32
rounds: 4
# query: black box (query access only); pgd: white box, gradients through the policy.
method: query
pgd_steps: 10
# Best candidate per intersection (true) or one for the whole network (false).
per_intersection: true

# true: query the defense followed by the controller (an attacker who knows the defense).
knows_defense: false
