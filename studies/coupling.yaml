# cpi2 study studies/coupling.yaml --out results/studies/coupling
name: coupling
description: >-
  The coupling task: a 45-degree corridor whose last stretch and goal lie in a sideways push of
  4 N. Stiffness structures of the C-DMP learners (full K_j; K_j kept diagonal; K_j fixed at
  150 I), the per-DoF PI² baseline beside them.
task: coupling
seeds: 10
rollouts: 2005
algorithms:
  cpi2: [full, diagonal, fixed]
  power: [full, diagonal, fixed]
  pi2: [diagonal]
