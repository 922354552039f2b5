//! The `trolley` command: the evaluation subcommands run, write their JSON, and reject bad options;
//! `--no-governor` turns the braking governor off.

use std::process::Command;

fn trolley() -> Command {
    Command::new(env!("CARGO_BIN_EXE_trolley"))
}

/// Runs `command` and asserts that it succeeded (showing its stderr if not).
fn run_ok(command: &mut Command) -> std::process::Output {
    let out = command.output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

#[test]
fn eval_perception_writes_the_report_and_the_dump() {
    let dir = std::env::temp_dir().join(format!("trolley-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let json = dir.join("report.json");
    let dump = dir.join("dump.json");
    let out = run_ok(
        trolley()
            .args([
                "eval-perception",
                "--seed",
                "3",
                "--trials",
                "30",
                "--lidar-trials",
                "10",
                "--sigma",
                "2",
            ])
            .arg("--json")
            .arg(&json)
            .arg("--dump")
            .arg(&dump),
    );
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("MONO") && text.contains("LIDAR") && text.contains("DOCKING"),
        "{text}"
    );

    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(report["mono"].as_array().unwrap().len(), 2);
    let dump: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&dump).unwrap()).unwrap();
    assert_eq!(dump["format"], 1);
    assert_eq!(dump["camera_matrix"][0][0], 900.0);
    assert_eq!(dump["object_points"].as_array().unwrap().len(), 6);
    let case = &dump["cases"][0];
    assert_eq!(case["image_points"].as_array().unwrap().len(), 6);
    assert_eq!(case["outlier"].as_array().unwrap().len(), 6);
    assert_eq!(case["truth"]["R"].as_array().unwrap().len(), 3);
    assert_eq!(case["truth"]["t"].as_array().unwrap().len(), 3);
    assert!(case.get("estimate").is_some());
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn eval_fork_reports_the_trials() {
    let out = trolley()
        .args(["eval-fork", "--trials", "6"])
        .output()
        .unwrap();
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("confirmed correctly 3, refused correctly 3, wrong or faulted 0"),
        "{text}"
    );
}

#[test]
fn bad_options_are_rejected() {
    let out = trolley()
        .args(["eval-perception", "--sigma=-1"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--sigma"));
    let out = trolley()
        .args(["eval-perception", "--outlier-rate", "2"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let out = trolley()
        .args(["eval-perception", "--min-keypoint", "1.5"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--min-keypoint"));
    for (flag, value) in [("--crop-sigma", "-1"), ("--min-box-iou", "1.5")] {
        let out = trolley()
            .args(["eval-perception", &format!("{flag}={value}")])
            .output()
            .unwrap();
        assert!(!out.status.success(), "{flag} {value}");
        assert!(
            String::from_utf8_lossy(&out.stderr).contains(flag),
            "{flag}"
        );
    }
    #[cfg(feature = "learned")]
    {
        // weights that are not there: an error naming the file
        let out = trolley()
            .args([
                "eval-perception",
                "--trials",
                "1",
                "--lidar-trials",
                "1",
                "--learned-trials",
                "1",
                "--weights",
                "no/such/dir",
            ])
            .output()
            .unwrap();
        assert!(!out.status.success());
        assert!(
            String::from_utf8_lossy(&out.stderr).contains("detector.safetensors"),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let out = trolley()
            .args(["train", "keypoints", "--learning-rate", "0"])
            .output()
            .unwrap();
        assert!(!out.status.success());
        assert!(String::from_utf8_lossy(&out.stderr).contains("--learning-rate"));
        // the keypoint emphasis, the weight average and the validation interval: bad values and
        // the other networks (the keypoints' options only) are refused before anything is
        // rendered
        for (net, flag, value) in [
            ("keypoints", "--hidden-weight", "0"),
            ("keypoints", "--hidden-weight", "NaN"),
            ("keypoints", "--hard-share", "1.5"),
            ("keypoints", "--hard-share", "-0.1"),
            ("keypoints", "--validate-every", "0"),
            ("detector", "--hard-share", "0.5"),
            ("refiner", "--hidden-weight", "2"),
            ("keypoints", "--focus-share", "1.5"),
            ("keypoints", "--focus-share", "NaN"),
            ("keypoints", "--ema", "1"),
            ("keypoints", "--ema", "-0.1"),
            ("detector", "--focus-share", "0.5"),
            ("refiner", "--ema", "0.998"),
            ("detector", "--hard-every", "400"),
            ("keypoints", "--far", "100"),
            ("refiner", "--refine-crop", "40"),
            ("detector", "--refine-crop", "64"),
            ("keypoints", "--refine-crop", "64"),
            ("detector", "--rank-weight", "-1"),
            ("detector", "--rank-weight", "NaN"),
            ("detector", "--off-share", "1.5"),
            ("detector", "--off-share", "NaN"),
            ("refiner", "--rank-weight", "1"),
            ("keypoints", "--off-share", "0.25"),
        ] {
            let out = trolley()
                .args([
                    "train",
                    net,
                    &format!("{flag}={value}"),
                    "--out",
                    "no/such/dir",
                ])
                .output()
                .unwrap();
            assert!(!out.status.success(), "{net} {flag} {value}");
            let err = String::from_utf8_lossy(&out.stderr);
            assert!(err.contains(flag), "{net} {flag} {value}: {err}");
        }
        // a refiner fine-tune keeps the crop side of its initial weights
        let out = trolley()
            .args([
                "train",
                "refiner",
                "--refine-crop",
                "64",
                "--init",
                "robot/weights/refiner.safetensors",
                "--out",
                "no/such/dir",
            ])
            .output()
            .unwrap();
        assert!(!out.status.success());
        assert!(String::from_utf8_lossy(&out.stderr).contains("--refine-crop"));
        // switches of the detector alone
        for (net, flag) in [
            ("refiner", "--keep-best"),
            ("keypoints", "--keep-best"),
            ("refiner", "--save-checkpoints"),
            ("keypoints", "--save-checkpoints"),
        ] {
            let out = trolley()
                .args(["train", net, flag, "--out", "no/such/dir"])
                .output()
                .unwrap();
            assert!(!out.status.success(), "{net} {flag}");
            let err = String::from_utf8_lossy(&out.stderr);
            assert!(err.contains(flag), "{net} {flag}: {err}");
        }
    }
    let out = trolley().args(["no-such-command"]).output().unwrap();
    assert!(!out.status.success());
}

#[test]
fn no_governor_turns_the_braking_governor_off() {
    // Random scenario seed 1: the governor scales some of the planner's commands.
    let dir = std::env::temp_dir().join(format!("trolley-cli-governor-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let speed_capped = |extra: &[&str]| {
        let json = dir.join(format!("batch{}.json", extra.len()));
        run_ok(
            trolley()
                .args(["batch", "--seeds", "1..2"])
                .args(extra)
                .arg("--json")
                .arg(&json),
        );
        let runs: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        assert_eq!(runs.as_array().map(Vec::len), Some(1), "{runs}");
        runs[0]["events"]["SpeedCapped"].as_u64().unwrap_or(0)
    };
    let governed = speed_capped(&[]);
    let ungoverned = speed_capped(&["--no-governor"]);
    assert!(
        governed > 0,
        "the governor scaled no command of seed 1: if the mission changed, pick a seed whose \
         `trolley batch` run counts SpeedCapped events"
    );
    assert_eq!(ungoverned, 0, "--no-governor still scaled commands");
    std::fs::remove_dir_all(&dir).ok();
}
