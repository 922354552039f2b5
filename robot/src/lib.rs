//! The trolley-collection robot program (perception, fork control, mission, simulator).
