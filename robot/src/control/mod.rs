//! Low-level control: the fork controller and its simulated plant.

pub mod fork;

pub use fork::{
    ForkCommand, ForkConfig, ForkConfigError, ForkController, ForkEvent, ForkFault, ForkGeometry,
    ForkOutput, ForkPlant, ForkPlantParams, ForkState, ForkTarget, TrolleyLoad,
};
