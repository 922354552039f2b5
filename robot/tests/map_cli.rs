//! `trolley map` writes a map_server map that loads back and that AMCL accepts; bad
//! `--localization` values are rejected.

use std::process::Command;

use robot::localization::{Amcl, AmclParams, Initial};
use robot::mapping::io::load;

const ROOM: &str = r#"
name = "cli room"
robot = [1.5, 1.5, 0.0]
trolley = [6.0, 4.0, 1.0]
return_spot = [1.5, 4.0, 0.0]
[[walls]]
from = [0.0, 0.0]
to = [8.0, 0.0]
[[walls]]
from = [8.0, 0.0]
to = [8.0, 5.5]
[[walls]]
from = [8.0, 5.5]
to = [0.0, 5.5]
[[walls]]
from = [0.0, 5.5]
to = [0.0, 0.0]
[[discs]]
centre = [4.0, 2.8]
radius = 0.4
"#;

fn trolley() -> Command {
    Command::new(env!("CARGO_BIN_EXE_trolley"))
}

#[test]
fn map_command_writes_a_loadable_map() {
    let dir = std::env::temp_dir().join(format!("trolley-map-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let scenario = dir.join("room.toml");
    std::fs::write(&scenario, ROOM).unwrap();
    let out = trolley()
        .arg("map")
        .arg(&scenario)
        .arg("--out")
        .arg(&dir)
        .args(["--seed", "2"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("IoU") && text.contains("drift"), "{text}");
    assert!(dir.join("map.png").is_file());
    let map = load(&dir.join("map.yaml")).unwrap();
    assert!(map.occupied_count() > 100, "{}", map.occupied_count());
    Amcl::new(AmclParams::default(), &map, Initial::Global, 1).unwrap();
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_localization_mode_is_rejected() {
    let out = trolley()
        .args(["sim", "--localization", "gps"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--localization"));
    let out = trolley()
        .args(["map", "no-such-scenario"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("no-such-scenario"));
}
