from sb3_dfbt.bpql.bpql import BPQL, FlattenDelayedObservation
from sb3_dfbt.bpql.policies import BPQLPolicy

__all__ = ["BPQL", "BPQLPolicy", "FlattenDelayedObservation"]
