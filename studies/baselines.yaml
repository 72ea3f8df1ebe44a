# cpi2 study studies/baselines.yaml --out results/studies/baselines
name: baselines
description: >-
  The PI² baseline (per-DoF DMP tracked with diagonal gains) under each choice the paper leaves
  open, one at a time, on via-points; C-PI² and PoWER with the defaults for reference. The initial
  errors are those of the demonstration fit, before any learning.
task: via-points
seeds: 10
rollouts: 2005
algorithms:
  pi2: [diagonal]
variants:
  - name: defaults
    preset: defaults
    algorithms: {cpi2: [full], power: [full], pi2: [diagonal]}
  - name: feed-forward
    settings: {policy: {dmp_feedforward: true}}
  - name: critical damping
    settings: {policy: {dmp_damping: critical}}
  - name: "nu_end 0.1"
    settings: {policy: {dmp_nu_end: 0.1}}
  - name: "nu_end 0.001"
    settings: {policy: {dmp_nu_end: 0.001}}
  - name: "K0 300"
    settings: {policy: {dmp_stiffness_init: 300.0}}
  - name: "width 1.0"
    settings: {policy: {dmp_width: 1.0}}
  - name: "width 2.0"
    settings: {policy: {dmp_width: 2.0}}
