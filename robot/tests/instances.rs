//! The instance loader reads the shared reference file and rejects malformed files by name.

use robot::instances::{InstanceError, Stage, load, parse, reference_path};

#[test]
fn reference_instances_load() {
    let set = load(&reference_path()).unwrap();
    assert_eq!(set.n, 40);
    assert_eq!(set.instances.len(), 40);
    let dock = set
        .instances
        .iter()
        .filter(|i| i.stage == Stage::Dock)
        .count();
    assert_eq!(dock, 20);
    assert!(
        set.instances
            .iter()
            .all(|i| i.reference.is_some() && i.n20.is_some())
    );
}

#[test]
fn missing_file_is_an_error() {
    let err = load(std::path::Path::new("no/such/instances.json")).unwrap_err();
    assert!(matches!(err, InstanceError::Io { .. }), "{err}");
}

const ONE: &str = r#"{"format": 1, "N": 40, "dt": 0.1, "instances": [
 {"name": "a", "stage": "dock", "x0": [0,0,0], "goal": [1,1,0],
  "obstacles": [[5,5,0.5],[1000,1000,0.1],[1000,1000,0.1],[1000,1000,0.1],[1000,1000,0.1],[1000,1000,0.1],[1000,1000,0.1],[1000,1000,0.1]],
  "target": [2,1]}]}"#;

#[test]
fn minimal_file_without_references_is_valid() {
    let set = parse(ONE, "one.json").unwrap();
    assert!(set.instances[0].reference.is_none());
}

#[test]
fn malformed_files_name_the_problem() {
    let err = parse(&ONE.replace("\"dock\"", "\"hover\""), "x.json").unwrap_err();
    assert!(err.to_string().contains("hover"), "{err}");
    let err = parse(&ONE.replace("[5,5,0.5],", ""), "x.json").unwrap_err();
    assert!(matches!(err, InstanceError::Format { .. }), "{err}");
    let err = parse(&ONE.replace("[5,5,0.5]", "[5,5,-1]"), "x.json").unwrap_err();
    assert!(err.to_string().contains("radius"), "{err}");
    let err = parse(&ONE.replace("\"target\"", "\"tgt\""), "x.json").unwrap_err();
    assert!(err.to_string().contains("target"), "{err}");
}
