# cpi2 study studies/goal.yaml --out results/studies/goal
name: goal
description: >-
  Via-points and the goal. The paper's cost has no goal term: how far from the goal each algorithm
  ends at T, and at rest (the last reference and stiffness held for 1 s); what a terminal cost on
  the goal (PI²'s phi, weight w_g) and a longer rollout (0.75 s, the demonstration still 0.5 s) do.
task: via-points
seeds: 10
rollouts: 2005
algorithms: [cpi2, power, pi2]
variants:
  - name: paper cost
    preset: defaults
  - name: "w_g 1e6"
    settings: {task: {goal_weight: 1.0e+6}}
  - name: "w_g 1e8"
    preset: goal
  - name: "w_g 1e10"
    settings: {task: {goal_weight: 1.0e+10}}
  - name: "T 0.75 s"
    preset: horizon
  - name: "T 0.75 s, w_g 1e8"
    preset: horizon
    settings: {task: {goal_weight: 1.0e+8}}
