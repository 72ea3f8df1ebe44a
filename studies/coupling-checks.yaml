# cpi2 study studies/coupling-checks.yaml --out results/studies/coupling-checks
name: coupling-checks
description: >-
  How robust the coupling result is: other seeds, the paper's attractor exploration (3 cm), a
  weaker and a stronger push, no hold at the goal, and a divergent ridge under the push.
task: coupling
seeds: 10
rollouts: 2005
algorithms:
  cpi2: [full, diagonal]
  power: [full, diagonal]
variants:
  - name: seeds 10-19
    seed_offset: 10
  - name: "xi^X 0.03"
    settings: {exploration: {mu: 0.03}}
  - name: push 2 N
    settings: {plant: {field: {push: [0.0, 2.0]}}}
  - name: push 6 N
    settings: {plant: {field: {push: [0.0, 6.0]}}}
  - name: no hold (T 0.5 s)
    settings: {plant: {duration: 0.5}, demo: {duration: null}, policy: {n_basis: 10}}
  - name: ridge 400 N/m
    settings: {plant: {field: {divergence: 400.0}}}
