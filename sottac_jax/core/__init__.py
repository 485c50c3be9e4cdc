"""The numerical core: the policy gradient and curvature operators, the solvers, the policies and the critics."""
