from hiem_sb3.hiem.acting import HIEMState
from hiem_sb3.hiem.hiem import HIEM
from hiem_sb3.hiem.policies import CnnPolicy, HIEMPolicy, MlpPolicy

__all__ = ["HIEM", "CnnPolicy", "HIEMPolicy", "HIEMState", "MlpPolicy"]
