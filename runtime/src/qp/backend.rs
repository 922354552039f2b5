//! The interface through which the SQP solves its QP subproblems: the Riccati interior point
//! ([`QpSolver`]) on the embedded path, Clarabel (`reference::ClarabelQp`, feature `std`) as
//! the reference and comparison point.

use super::{OcpQp, QpInfo, QpIterate, QpSettings, QpSettingsError, QpSolver, QpStatus, WarmStart};

/// A solver for [`OcpQp`] that reports the primal-dual solution as a [`QpIterate`].
///
/// The SQP reads the step and every multiplier from [`QpBackend::iterate`] after a solve and
/// may write a starting point into [`QpBackend::iterate_mut`] before one; a backend without
/// warm starts treats every start as [`WarmStart::Cold`].
pub trait QpBackend<
    const N: usize,
    const NX: usize,
    const NU: usize,
    const NG: usize,
    const NGN: usize,
>: Sized
{
    /// Whether the backend needs every Hessian stage block positive semidefinite. `false`
    /// means it solves QPs whose blocks are indefinite as long as the QP is convex on the null
    /// space of the dynamics, and reports [`QpStatus::NotConvex`] when it is not.
    const NEEDS_CONVEX_BLOCKS: bool = true;

    /// A backend with validated settings.
    ///
    /// # Errors
    /// The first invalid settings field.
    fn new(settings: QpSettings) -> Result<Self, QpSettingsError>;

    /// Replaces the settings.
    ///
    /// # Errors
    /// The first invalid field; the old settings stay.
    fn set_settings(&mut self, settings: QpSettings) -> Result<(), QpSettingsError>;

    /// The settings in use.
    fn settings(&self) -> &QpSettings;

    /// Solves `qp` from `start`; the status is also in [`QpBackend::info`].
    fn solve(&mut self, qp: &OcpQp<N, NX, NU, NG, NGN>, start: WarmStart) -> QpStatus;

    /// The solution after [`QpStatus::Solved`] (otherwise the last iterate).
    fn iterate(&self) -> &QpIterate<N, NX, NU, NG, NGN>;

    /// The starting point of the next warm solve.
    fn iterate_mut(&mut self) -> &mut QpIterate<N, NX, NU, NG, NGN>;

    /// What the last solve reported.
    fn info(&self) -> &QpInfo;
}

impl<const N: usize, const NX: usize, const NU: usize, const NG: usize, const NGN: usize>
    QpBackend<N, NX, NU, NG, NGN> for QpSolver<N, NX, NU, NG, NGN>
{
    const NEEDS_CONVEX_BLOCKS: bool = false;

    fn new(settings: QpSettings) -> Result<Self, QpSettingsError> {
        QpSolver::new(settings)
    }

    fn set_settings(&mut self, settings: QpSettings) -> Result<(), QpSettingsError> {
        QpSolver::set_settings(self, settings)
    }

    fn settings(&self) -> &QpSettings {
        QpSolver::settings(self)
    }

    fn solve(&mut self, qp: &OcpQp<N, NX, NU, NG, NGN>, start: WarmStart) -> QpStatus {
        QpSolver::solve(self, qp, start)
    }

    fn iterate(&self) -> &QpIterate<N, NX, NU, NG, NGN> {
        QpSolver::iterate(self)
    }

    fn iterate_mut(&mut self) -> &mut QpIterate<N, NX, NU, NG, NGN> {
        QpSolver::iterate_mut(self)
    }

    fn info(&self) -> &QpInfo {
        QpSolver::info(self)
    }
}
