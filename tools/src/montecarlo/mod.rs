//! `se3 montecarlo`: the region-of-attraction experiment.
//!
//! Random initial conditions around the reference's start: attitude uniform on
//! SO(3) (a normalised 4-D Gaussian quaternion), position offset, velocity and
//! angular velocity uniform in balls of the configured radii. By default the
//! vehicle is model-matched (`m = m̂`) so that convergence means `ε → 0`.
//! Besides the random runs, two fixed starts are always flown (unless
//! `montecarlo.upside_down_starts = false`): the paper's initial state turned
//! upside down, `R = diag(1,−1,−1)` and `diag(−1,1,−1)`, so the hardest starts
//! are always in the sample. Random run `i` is seeded with `seed + i`: any run
//! can be replayed alone with `--seed <its seed> --runs 1`.
//!
//! Every run also gets the least excursion the law's structure allows from its
//! start ([`se3_controller::recovery`], docs/controller-math.md (R1)–(R6)): the
//! structural bound, with the most braking Remark 11 permits and no thrust
//! floor, given the time the run's own attitude recovery kept the thrust axis at
//! or below the horizontal.

mod in_process;
pub mod stack;

pub use in_process::*;
