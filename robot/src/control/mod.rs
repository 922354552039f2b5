//! Control: the fork controller and its simulated plant, the mission state machine and the
//! NMPC planner.

pub mod fork;
pub mod mission;
pub mod planner;

pub use fork::{
    ForkCommand, ForkConfig, ForkConfigError, ForkController, ForkEvent, ForkFault, ForkGeometry,
    ForkOutput, ForkPlant, ForkPlantParams, ForkState, ForkTarget, TrolleyLoad,
};
