"""The local optimal control problem: its formulation, the Ipopt and Gauss-Newton SQP solvers, the executors."""
