# A sensitivity, not a fit: the paper does not state its initial stiffness.  With K_j = 300 I
# (C-DMP and the PI² baseline's gains alike) the three algorithms land near the paper's counts
# (docs/science.md, studies/ablation.yaml).  Nothing else differs from config/defaults.yaml.
policy:
  stiffness_init: 300.0
