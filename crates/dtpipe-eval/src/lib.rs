//! Evaluation of return-conditioned policies in robosuite, many envs at once.
//!
//! An [`Evaluation`] starts N env workers (the `dtpipe-envs` bridge), rebuilt from the
//! `env_args` recorded in the policy's metadata, and steps every live episode in lockstep: all
//! workers step concurrently, then one batched forward pass of the `dtpipe-runtime` policy
//! chooses every episode's next action. Episodes end on task success or at the horizon; the
//! return-to-go is decremented with the reward spec the training data used. A worker that
//! crashes or hangs is replaced and its episode re-run from its seed.
//!
//! The result is a [`Report`] (`schemas/eval-report.md`): the success rate with a 95% Wilson
//! interval, per-episode rows, throughput and the policy's metadata. A target-return sweep and
//! its figure, and a scripted-controller reference score, are built on the same loop.
//!
//! It does not train or export, and holds no physics: the env facts come from the workers.
