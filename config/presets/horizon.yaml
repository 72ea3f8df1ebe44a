# A longer rollout: the demonstration keeps its 0.5 s and then rests at the goal, the rollout runs
# 0.75 s, and the basis keeps its density (15 Gaussians over 0.75 s, as 10 over 0.5 s).
plant:
  duration: 0.75
demo:
  duration: 0.5
policy:
  n_basis: 15
