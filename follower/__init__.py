"""teleonudge.follower — the human as modelled: EKF belief, phase-dependent LQG gains, HSMM
phase inference, intent inference and the follower operator (thesis 4.1.2, 4.3.2)."""
