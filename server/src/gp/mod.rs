//! Gaussian-process correction of the world model (report §2.3, §3.2), f64 throughout.
//!
//! Self-contained: nothing here knows about the planner, the trainer or the sessions.
//!
//! - [`kernel`]: RBF, Matérn ν ∈ {1/2, 3/2, 5/2} and spectral-mixture kernels with ARD and an
//!   output scale, their cross-covariance builders and analytic hyperparameter gradients.
//! - [`exact`]: one exact GP (constant mean, Gaussian noise with a 1e-4 floor), its per-point
//!   marginal log-likelihood and gradient (eq. 2.3.6), the posterior, Adam, and
//!   [`exact::MultiOutputGp`] (B independent GPs sharing inputs).
//! - [`inducing`]: rank-capped greedy pivoted Cholesky and farthest-point sampling.
//! - [`cache`]: variational conditioning (eq. 3.2.4–3.2.5) into an O(m) mean cache.
//! - [`linalg`]: the jitter-ladder Cholesky every solve goes through, and [`GpError`].
//! - [`refit`]: the whole refit (hyperparameter steps, inducing points, caches) for B outputs,
//!   on shared inputs or on inputs of each output's own.
//! - [`dkl`]: deep kernel learning: the shared feature extractor whose per-output slices the
//!   GPs take as inputs, trained through their MLL.

pub mod cache;
pub mod dkl;
pub mod exact;
pub mod inducing;
pub mod kernel;
pub mod linalg;
pub mod refit;

pub use cache::{CacheOptions, VariationalCache};
pub use dkl::{feature_slice, DeepKernel, FeatureExtractor};
pub use exact::{Adam, ExactGp, ExactPosterior, HyperSpace, MultiOutputGp, NOISE_FLOOR};
pub use inducing::{farthest_point_sampling, pivoted_cholesky, pivoted_cholesky_kernel, pivoted_cholesky_shared, PivotedCholesky};
pub use kernel::{Kernel, KernelKind, MAX_SM_COMPONENTS};
pub use linalg::{psd_safe_cholesky, Cholesky, GpError, JitterLadder};
pub use refit::{gather_rows, refit, refit_per_output, InducingMode, MultiOutputCache, RefitConfig, RefitReport};
