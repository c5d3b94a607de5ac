"""Type stubs of the Rust extension module (crates/dtpipe-py/src/lib.rs)."""

from os import PathLike
from typing import Any, Literal, Sequence, Union

import numpy as np
import numpy.typing as npt

__version__: str

class NotAPolicyError(ValueError):
    """The file is not a policy ``dtpipe export-onnx`` wrote (or one of a format this runtime
    does not read)."""

Target = Union[str, float]
"""``"p95"`` (a percentile of the training returns, ``"p0"`` … ``"p100"``) or a return."""

class Policy:
    """An exported dtpipe policy, loaded with tract."""

    @staticmethod
    def load(path: Union[str, PathLike[str]], threads: int = 1) -> "Policy":
        """Loads the ONNX policy at ``path``; a forward pass uses up to ``threads`` threads.

        Raises ``OSError`` if the file cannot be read and ``NotAPolicyError`` if it is not a
        dtpipe policy."""
    @property
    def metadata(self) -> dict[str, Any]:
        """The policy's metadata (``schemas/onnx-policy.md``): obs keys, K, head, the training
        returns' percentiles, reward spec, env_args, schedule."""
    @property
    def obs_dim(self) -> int: ...
    @property
    def action_dim(self) -> int: ...
    @property
    def context(self) -> int:
        """K: the most steps the policy looks back on."""
    @property
    def obs_keys(self) -> list[tuple[str, int]]:
        """The observation keys, in the order the obs vector concatenates them, with sizes."""
    def episode(
        self,
        target: Target | None = None,
        seed: int = 0,
        sample: bool = True,
        select: Literal["sample", "mode", "component-mean"] | None = None,
    ) -> "Episode":
        """A new episode conditioned on ``target`` (default ``"p95"``). With ``sample`` the
        actions are drawn with a generator seeded by ``seed``; without, the mode of the most
        likely component is taken. ``select`` names the rule instead (``dtpipe eval
        --select``): ``"component-mean"`` draws a component by its weight and takes its mean."""
    def act_batch(
        self, episodes: Sequence["Episode"], obs: npt.NDArray[np.floating[Any]]
    ) -> npt.NDArray[np.float32]:
        """One step of many episodes in one forward pass: row i of ``obs`` (n × obs_dim,
        float32 or float64) is episode i's observation. Returns n × action_dim float32
        actions. A failed step changes no episode. The GIL is released while tract runs."""

class Episode:
    """One episode's context: the last K steps, the return-to-go and the sampling stream."""

    def act(self, obs: npt.NDArray[np.floating[Any]]) -> npt.NDArray[np.float32]:
        """Adds this step's observation (1-D, obs_dim long, float32 or float64) and returns
        the action (float32, action_dim long, in [-1, 1]). Raises ``ValueError`` for an
        observation of the wrong length or with a non-finite value, ``TypeError`` for one that
        is not a float array. The GIL is released while tract runs."""
    def observe_reward(self, reward: float) -> None:
        """Subtracts the reward the last action earned from the return-to-go."""
    @property
    def rtg(self) -> float:
        """The current return-to-go."""
    @property
    def target_return(self) -> float: ...
    @property
    def steps(self) -> int:
        """Actions taken so far."""
