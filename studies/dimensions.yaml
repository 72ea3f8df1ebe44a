# cpi2 study studies/dimensions.yaml --out results/studies/dimensions
name: dimensions
description: >-
  The via-points task in one, two and three dimensions (config/presets/via-points-1d.yaml, the
  defaults, config/presets/via-points-3d.yaml): C-PI², the PI² baseline and PoWER, with the
  largest coupling term |K_ij| (i ≠ j) of the learned K_t. Each K_j has D(D+1)/2 free entries:
  1, 3 and 6.
task: via-points
seeds: 10
rollouts: 2005
algorithms: [cpi2, pi2, power]
off_diagonal: true
variants:
  - name: D = 1
    preset: via-points-1d
  - name: D = 2
    preset: defaults
  - name: D = 3
    preset: via-points-3d
