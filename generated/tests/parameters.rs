//! The parameter packing follows the parameter order of the generated problems.

use generated::{approach, approach_dist, approach_n20, dock, dock_dist, dock_n20};
use generated::{return_trolley_dist_n20, return_trolley_n20};

#[test]
fn packed_parameters_follow_the_generated_names() {
    let goal = [1.0, 2.0, 3.0];
    let obstacles: [[f64; 3]; generated::OBSTACLES] =
        core::array::from_fn(|i| [10.0 * i as f64, 10.0 * i as f64 + 1.0, 0.5]);
    let p = generated::dock_parameters(goal, &obstacles, [7.0, 8.0]);
    for (i, name) in dock::PARAMETER_NAMES.iter().enumerate() {
        let expected = match *name {
            "xg" => 1.0,
            "yg" => 2.0,
            "thg" => 3.0,
            "xt" => 7.0,
            "yt" => 8.0,
            other => {
                let (kind, index) = other.split_once('_').unwrap();
                let o = obstacles[index.parse::<usize>().unwrap()];
                match kind {
                    "xo" => o[0],
                    "yo" => o[1],
                    "r" => o[2],
                    _ => panic!("unexpected parameter {other}"),
                }
            }
        };
        assert_eq!(p[i], expected, "{name}");
    }
    let a = generated::approach_parameters(goal, &obstacles);
    assert_eq!(a[..], p[..approach::NP]);
    assert_eq!(approach::PARAMETER_NAMES, approach_n20::PARAMETER_NAMES);
    assert_eq!(dock::PARAMETER_NAMES, dock_n20::PARAMETER_NAMES);
    // the distance-constraint baselines pack alike
    assert_eq!(approach::PARAMETER_NAMES, approach_dist::PARAMETER_NAMES);
    assert_eq!(dock::PARAMETER_NAMES, dock_dist::PARAMETER_NAMES);
    assert_eq!(
        return_trolley_n20::PARAMETER_NAMES,
        return_trolley_dist_n20::PARAMETER_NAMES
    );
}

/// The baseline's obstacle constraint is the plain distance `h(x_{k+1}) >= 0`, the CBF's is
/// `h(x_{k+1}) - (1 - 0.3) h(x_k) >= 0`: their difference is `0.7 h(x_k)`, whatever the input.
#[test]
fn distance_variant_constrains_the_next_state_only() {
    let goal = [3.0, 0.0, 0.0];
    let mut obstacles = [generated::PARKED_OBSTACLE; generated::OBSTACLES];
    obstacles[0] = [2.0, 0.5, 0.8];
    let p = generated::dock_parameters(goal, &obstacles, [4.0, 0.0]);
    let x = [0.2, -0.1, 0.3];
    let h0 = (x[0] - 2.0_f64).powi(2) + (x[1] - 0.5_f64).powi(2) - 0.8_f64.powi(2);
    for u in [[0.0, 0.0, 0.0], [0.4, 0.5, 0.0], [-0.2, -1.0, 0.1]] {
        let mut g_cbf = [0.0; dock::NG];
        let mut g_dist = [0.0; dock_dist::NG];
        dock::stage_constraints(&x, &u, &p, &mut g_cbf);
        dock_dist::stage_constraints(&x, &u, &p, &mut g_dist);
        let mut next = [0.0; 3];
        dock::dynamics(&x, &u, &p, &mut next);
        let h1 = (next[0] - 2.0_f64).powi(2) + (next[1] - 0.5_f64).powi(2) - 0.8_f64.powi(2);
        let i = dock::STAGE_CONSTRAINT_NAMES
            .iter()
            .position(|n| *n == "obstacle_0")
            .unwrap();
        assert!((g_dist[i] - h1).abs() < 1e-12, "{} vs {h1}", g_dist[i]);
        assert!((g_dist[i] - g_cbf[i] - 0.7 * h0).abs() < 1e-12);
        // the field-of-view constraint is the same in both
        let fov = dock::STAGE_CONSTRAINT_NAMES
            .iter()
            .position(|n| *n == "fov")
            .unwrap();
        assert!((g_dist[fov] - g_cbf[fov]).abs() < 1e-12);
    }
}
