"""Stable-Baselines3 extension: HIEM, the paper's baselines, metrics and evaluation for ObjectSearch-v0."""

from hiem_sb3 import _deprecated
from hiem_sb3.common.baselines import RandomPolicy
from hiem_sb3.common.callbacks import ObjectSearchEvalCallback
from hiem_sb3.common.evaluation import Episode, evaluate, load_episodes, make_episodes, save_episodes
from hiem_sb3.common.extractors import HIEMTrunkExtractor, wrap_history
from hiem_sb3.common.vec_env import ObjectSearchVecEnv, make_vec_env
from hiem_sb3.dqn import HindsightDQN, HindsightDQNPolicy
from hiem_sb3.hiem import HIEM, HIEMPolicy
from hiem_sb3.option_critic import OptionCritic, OptionCriticPolicy
from hiem_sb3.pretrained import list_pretrained, load_pretrained, pretrained_info
from hiem_sb3.privileged import OraclePolicy

_deprecated.install()  # the old paths of the privileged code, for one release

__version__ = "0.1.0"

__all__ = [
    "HIEM",
    "Episode",
    "HIEMPolicy",
    "HIEMTrunkExtractor",
    "HindsightDQN",
    "HindsightDQNPolicy",
    "ObjectSearchEvalCallback",
    "ObjectSearchVecEnv",
    "OptionCritic",
    "OptionCriticPolicy",
    "OraclePolicy",
    "RandomPolicy",
    "__version__",
    "evaluate",
    "list_pretrained",
    "load_pretrained",
    "load_episodes",
    "make_vec_env",
    "make_episodes",
    "pretrained_info",
    "save_episodes",
    "wrap_history",
]
