"""teleonudge.leader — recommenders that reason through the follower model: the receding-horizon
Stackelberg leader (eqs. 4.13–4.14) and a continuous bilevel leader (eq. 4.2)."""
