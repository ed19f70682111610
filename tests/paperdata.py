"""Numbers from the paper (Table I, Section IV) and the issue's reference figures."""

from mavswarm.control import FollowerGains

PAPER_GAINS = [FollowerGains(1.0, 1.0, 1.5, 1.5), FollowerGains(1.0, 1.0, 1.5, 1.5)]
REQUIREMENT_S = 0.0182
