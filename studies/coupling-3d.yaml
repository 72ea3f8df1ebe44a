# cpi2 study studies/coupling-3d.yaml --out results/studies/coupling-3d
name: coupling-3d
description: >-
  The coupling task in three dimensions (config/presets/coupling-3d.yaml): a corridor from the
  origin to (1.0, 0.6, 0.8) m, aligned with no coordinate axis, whose last stretch and goal lie
  in a 4 N push across it. Stiffness structures of the C-DMP learners (full K_j, 6 free entries;
  K_j kept diagonal; K_j fixed at 150 I), the per-DoF PI² baseline beside them.
task: coupling
seeds: 10
rollouts: 2005
off_diagonal: true
algorithms:
  cpi2: [full, diagonal, fixed]
  power: [full, diagonal]
  pi2: [diagonal]
variants:
  - name: D = 3
    preset: coupling-3d
