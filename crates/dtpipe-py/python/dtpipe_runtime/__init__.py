"""dtpipe's policy runtime for Python: run a policy exported by ``dtpipe export-onnx`` from numpy.

The numbers come from the Rust runtime the ``dtpipe eval`` loop uses (tract; no PyTorch, no
onnxruntime). A policy keeps each episode's context (the last K steps, previous actions, the
return-to-go) and its sampling stream::

    import dtpipe_runtime as dr

    policy = dr.Policy.load("policy.onnx", threads=1)
    episode = policy.episode(target="p95", seed=0)
    action = episode.act(obs)          # obs: 1-D float32/float64, policy.obs_dim long
    episode.observe_reward(reward)     # the reward that action earned (the policy's reward spec)
"""

from ._dtpipe_runtime import Episode, NotAPolicyError, Policy, __version__

__all__ = ["Episode", "NotAPolicyError", "Policy", "__version__"]
