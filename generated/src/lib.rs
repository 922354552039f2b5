//! The trolley-collection NMPC problems, compiled at build time (placeholder until build.rs lands).
#![no_std]
