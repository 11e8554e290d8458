//! Bearing-only Monte Carlo flights (docs/design.md's `lodestar montecarlo`).
//!
//! Each run flies the true UAV (eq. 2 with the perturbation `W`) along a
//! reference through observation areas separated by gaps; inside an area the
//! camera sees landmarks whose map positions are off by a few metres, and the
//! tangents of the bearing angles carry their own error (eq. 3). The PKF's
//! estimate drives the eq. 23 controller; the PKF, its range-form variant, the
//! EKF and the UKF all run on exactly the same bearings and applied commands.
//! The statistics answer the two questions the paper's claims raise: is the
//! estimate unbiased (mean error at the end of the observation periods, with
//! its 95% interval) and is its covariance honest (ANEES against its 95%
//! chi-square bounds).
#![deny(missing_docs)]

pub mod plots;
pub mod scenario;
pub mod simulate;
pub mod statistics;

pub use scenario::{ObservationArea, Scenario};
pub use simulate::{run_monte_carlo, MonteCarloOptions, MonteCarloReport};
