//! Control: the fork controller and its simulated plant, the mission state machine, the
//! NMPC planner and the visual-servoing baseline.

pub mod fork;
pub mod governor;
pub mod mission;
pub mod planner;
pub mod servo;

pub use fork::{
    ForkCommand, ForkConfig, ForkConfigError, ForkController, ForkEvent, ForkFault, ForkGeometry,
    ForkOutput, ForkPlant, ForkPlantParams, ForkState, ForkTarget, TrolleyLoad,
};
