//! The parameter packing follows the parameter order of the generated problems.

use generated::{approach, approach_n20, dock, dock_n20};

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
}
