"""Human motion capture to G1 trajectories: io -> mapping -> ik -> post, composed by `pipeline`."""
