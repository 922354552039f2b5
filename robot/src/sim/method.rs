//! The methods compared on the same scenarios: the NMPC with obstacle CBFs (the paper's), the
//! NMPC with plain distance constraints, and visual servoing (the prior work).

use serde::Serialize;

use super::SimConfig;
use crate::control::mission::Controller;
use crate::control::planner::Constraints;

/// A planning and control method.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum Method {
    /// NMPC with discrete-time obstacle CBFs.
    Cbf,
    /// NMPC with plain distance constraints `h(x_k) >= 0`.
    Distance,
    /// Visual servoing: keep the trolley centred, drive at it; no obstacle model.
    VisualServo,
}

impl Method {
    /// Every method, the paper's first.
    pub const ALL: [Method; 3] = [Method::Cbf, Method::Distance, Method::VisualServo];

    /// The name used on the command line and in tables.
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Method::Cbf => "cbf",
            Method::Distance => "distance",
            Method::VisualServo => "servo",
        }
    }

    /// The method named `name` (`cbf`, `distance`, `servo`).
    ///
    /// # Errors
    /// An unknown name, with the known ones.
    pub fn parse(name: &str) -> Result<Self, String> {
        Self::ALL
            .into_iter()
            .find(|m| m.name() == name)
            .ok_or_else(|| format!("unknown method `{name}` (known: cbf, distance, servo)"))
    }

    /// `config` set up for this method.
    #[must_use]
    pub fn configure(self, mut config: SimConfig) -> SimConfig {
        let (constraints, controller) = match self {
            Method::Cbf => (Constraints::Cbf, Controller::Nmpc),
            Method::Distance => (Constraints::Distance, Controller::Nmpc),
            Method::VisualServo => (Constraints::Cbf, Controller::VisualServo),
        };
        config.planner.constraints = constraints;
        config.mission.controller = controller;
        config
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_configure() {
        for m in Method::ALL {
            assert_eq!(Method::parse(m.name()), Ok(m));
        }
        assert!(Method::parse("pid").unwrap_err().contains("known"));
        let c = Method::Distance.configure(SimConfig::default());
        assert_eq!(c.planner.constraints, Constraints::Distance);
        assert_eq!(c.mission.controller, Controller::Nmpc);
        let c = Method::VisualServo.configure(SimConfig::default());
        assert_eq!(c.mission.controller, Controller::VisualServo);
    }
}
