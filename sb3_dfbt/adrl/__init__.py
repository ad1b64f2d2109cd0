from sb3_dfbt.adrl.adrl import ADRL
from sb3_dfbt.adrl.policies import ADRLPolicy

__all__ = ["ADRL", "ADRLPolicy"]
