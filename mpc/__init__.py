"""Tracking MPC (CasADi + OSQP): the vehicle model, the tracker and its baselines."""
