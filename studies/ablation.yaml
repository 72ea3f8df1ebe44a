# cpi2 study studies/ablation.yaml --out results/studies/ablation
name: ablation
description: >-
  Via-points: what the coupling terms buy. C-PI² and PoWER with full K_j, with K_j kept diagonal
  (K12 = 0) and with K_j fixed at its initial value (only the attractors learn), PI² beside them;
  with the defaults and with the paper-regime preset (K_j = 300 I).
task: via-points
seeds: 10
rollouts: 2005
algorithms:
  cpi2: [full, diagonal, fixed]
  power: [full, diagonal, fixed]
  pi2: [diagonal]
variants:
  - name: defaults
    preset: defaults
  - name: paper-regime
    preset: paper-regime
  - name: literal PoWER decay
    settings: {learner: {power_decay: literal}}
    algorithms: {power: [full]}
