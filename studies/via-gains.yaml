# cpi2 study studies/via-gains.yaml --out results/studies/via-gains
name: via-gains
description: >-
  Via-gains: rollouts until both ||K_t - K_i||_F are within 10, 5 and 2 N/m, C-PI² and PoWER,
  with the initial stiffness fitted from the demonstrations' variability (the task's preset) and
  with K_j = 150 I. The initial errors are those of the initial stiffness.
task: via-gains
seeds: 10
rollouts: 2005
algorithms: [cpi2, power]
thresholds: [10.0, 5.0, 2.0]
variants:
  - name: fitted K0
  - name: "K0 = 150 I"
    settings: {policy: {fit_stiffness: false}}
