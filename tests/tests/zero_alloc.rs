//! The solver never allocates after construction: a counting global allocator sees zero
//! allocations on this thread across repeated cold solves, shifted warm starts and real-time
//! iterations of the dock and approach problems.
//!
//! The allocator is the workspace's only `unsafe` code: it counts and delegates to `System`.
//! Every library crate `forbid(unsafe_code)`s at its root.
#![allow(unsafe_code)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use generated::{Approach, Dock, approach_parameters, dock_parameters};
use robot::instances::{Stage, load, reference_path};
use runtime::sqp::{Sqp, SqpSettings, SqpStart};

struct Counting;

thread_local! {
    static ALLOCATIONS: Cell<usize> = const { Cell::new(0) };
}

fn count() {
    // `try_with`: the thread-local may already be gone while a thread shuts down.
    let _ = ALLOCATIONS.try_with(|c| c.set(c.get() + 1));
}

// SAFETY: every call is forwarded unchanged to the system allocator.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count();
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        count();
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn allocations() -> usize {
    ALLOCATIONS.with(Cell::get)
}

#[test]
fn repeated_solves_allocate_nothing() {
    let set = load(&reference_path()).unwrap();
    let dock = set
        .instances
        .iter()
        .find(|i| i.stage == Stage::Dock)
        .unwrap();
    let approach = set
        .instances
        .iter()
        .find(|i| i.stage == Stage::Approach)
        .unwrap();
    let p_dock = dock_parameters(dock.goal, &dock.obstacles, dock.target);
    let p_approach = approach_parameters(approach.goal, &approach.obstacles);
    // The workspaces are large: keep them off the test thread's stack.
    let mut dock_sqp = Box::new(Sqp::<Dock, 40, 3, 3, 9, 0>::new(SqpSettings::default()).unwrap());
    let mut approach_sqp =
        Box::new(Sqp::<Approach, 40, 3, 2, 8, 0>::new(SqpSettings::default()).unwrap());
    // Warm-up, outside the count.
    dock_sqp.solve(&dock.x0, &p_dock, SqpStart::Cold);
    approach_sqp.solve(&approach.x0, &p_approach, SqpStart::Cold);

    let before = allocations();
    for _ in 0..3 {
        dock_sqp.solve(&dock.x0, &p_dock, SqpStart::Cold);
        dock_sqp.solve(&dock.x0, &p_dock, SqpStart::Shifted);
        approach_sqp.solve(&approach.x0, &p_approach, SqpStart::Cold);
        approach_sqp.solve(&approach.x0, &p_approach, SqpStart::Warm);
        dock_sqp.rti_preparation(&p_dock, true);
        dock_sqp.rti_feedback(&dock.x0);
    }
    let during = allocations() - before;
    assert_eq!(during, 0, "{during} allocations during solves");

    // The counter works: an allocation on this thread is seen.
    let probe = Box::new([0u8; 64]);
    assert!(
        allocations() > before,
        "the counting allocator saw no allocation"
    );
    drop(probe);
}
