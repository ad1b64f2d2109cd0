from sb3_dfbt.dfbt_sac.dfbt_sac import DFBTSAC

__all__ = ["DFBTSAC"]
