//! Scenarios: TOML files in `robot/scenarios/` and a random generator by seed.
//!
//! ```toml
//! name = "airport hall"
//! duration = 150.0            # seconds before the run is declared failed
//! robot = [0.0, 0.0, 0.0]     # start pose (x, y, heading)
//! trolley = [12.0, 3.0, 1.57] # trolley pose (centre, heading of its nose)
//! return_spot = [1.0, -3.0, 3.14]
//! [[discs]]                   # pillars, bins
//! centre = [5.0, 1.0]
//! radius = 0.4
//! [[rects]]                   # counters, benches (yaw optional)
//! centre = [8.0, -2.0]
//! half = [1.5, 0.4]
//! [[walls]]                   # segments with a thickness (optional, 0.2 m)
//! from = [-3.0, -6.0]
//! to = [20.0, -6.0]
//! [[people]]                  # speed (1.2), delay (0) and looped (true) optional
//! waypoints = [[6.0, -5.0], [6.0, 5.0]]
//! [events]                    # all optional
//! push_trolley = { after_dock = 3.0, by = [0.25, 0.1, 0.15] }
//! fork_jam = true             # the fork jams once during the first lift
//! camera_blackout = [5.0, 9.0]
//! ```
//! Unknown fields are rejected; every error names the field.

use std::path::Path;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::world::{Disc, Person, Rect, TROLLEY_RADIUS, World};
use crate::noise::uniform;
use crate::perception::PlanarPose;

/// A scenario that could not be read.
#[derive(Debug, Error)]
pub enum ScenarioError {
    /// The file could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The path.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// The TOML is malformed or a field has the wrong type, is missing or is unknown.
    #[error("{0}")]
    Parse(#[from] toml::de::Error),
    /// A field has an invalid value.
    #[error("field `{field}`: {reason}")]
    Invalid {
        /// The field, e.g. `people[2].speed`.
        field: String,
        /// What is wrong.
        reason: String,
    },
}

fn default_duration() -> f64 {
    150.0
}
fn default_thickness() -> f64 {
    0.2
}
fn default_speed() -> f64 {
    1.2
}
fn default_true() -> bool {
    true
}

/// A static disc.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DiscSpec {
    /// Centre.
    pub centre: [f64; 2],
    /// Radius (m).
    pub radius: f64,
}

/// A static rectangle.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RectSpec {
    /// Centre.
    pub centre: [f64; 2],
    /// Half extents (m).
    pub half: [f64; 2],
    /// Rotation (rad).
    #[serde(default)]
    pub yaw: f64,
}

/// A wall segment with a thickness.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WallSpec {
    /// One end.
    pub from: [f64; 2],
    /// The other end.
    pub to: [f64; 2],
    /// Thickness (m).
    #[serde(default = "default_thickness")]
    pub thickness: f64,
}

/// A walking person.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PersonSpec {
    /// Waypoints (at least two).
    pub waypoints: Vec<[f64; 2]>,
    /// Speed (m/s).
    #[serde(default = "default_speed")]
    pub speed: f64,
    /// Start delay (s).
    #[serde(default)]
    pub delay: f64,
    /// Walk back to the first waypoint and repeat.
    #[serde(default = "default_true")]
    pub looped: bool,
}

/// Someone pushes the trolley while the robot docks.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PushSpec {
    /// Seconds after docking starts.
    pub after_dock: f64,
    /// Displacement in the trolley's own frame `(dx, dy, dtheta)`.
    pub by: [f64; 3],
}

/// Disturbances that exercise the failure handling.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Events {
    /// Push the trolley during docking.
    #[serde(default)]
    pub push_trolley: Option<PushSpec>,
    /// The fork jams once during the first lift.
    #[serde(default)]
    pub fork_jam: bool,
    /// The camera sees nothing during `[t0, t1]` (s).
    #[serde(default)]
    pub camera_blackout: Option<[f64; 2]>,
}

/// A scenario.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// Name.
    pub name: String,
    /// Time limit of the mission (s).
    #[serde(default = "default_duration")]
    pub duration: f64,
    /// Robot start pose `(x, y, heading)`.
    pub robot: [f64; 3],
    /// Trolley pose.
    pub trolley: [f64; 3],
    /// Return spot: the robot pose at drop-off.
    pub return_spot: [f64; 3],
    /// Static discs.
    #[serde(default)]
    pub discs: Vec<DiscSpec>,
    /// Static rectangles.
    #[serde(default)]
    pub rects: Vec<RectSpec>,
    /// Walls.
    #[serde(default)]
    pub walls: Vec<WallSpec>,
    /// People.
    #[serde(default)]
    pub people: Vec<PersonSpec>,
    /// Disturbances.
    #[serde(default)]
    pub events: Events,
}

fn invalid(field: String, reason: &str) -> ScenarioError {
    ScenarioError::Invalid {
        field,
        reason: reason.to_owned(),
    }
}

fn finite(field: &str, v: &[f64]) -> Result<(), ScenarioError> {
    if v.iter().all(|x| x.is_finite()) {
        Ok(())
    } else {
        Err(invalid(field.to_owned(), "must be finite"))
    }
}

impl Scenario {
    /// Parses and validates a scenario from TOML text.
    ///
    /// # Errors
    /// [`ScenarioError::Parse`] (the message names the field and the line) or
    /// [`ScenarioError::Invalid`].
    pub fn from_toml(text: &str) -> Result<Self, ScenarioError> {
        let s: Scenario = toml::from_str(text)?;
        s.validate()?;
        Ok(s)
    }

    /// Reads a scenario file.
    ///
    /// # Errors
    /// As [`Scenario::from_toml`], or [`ScenarioError::Io`].
    pub fn load(path: &Path) -> Result<Self, ScenarioError> {
        let text = std::fs::read_to_string(path).map_err(|source| ScenarioError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_toml(&text).map_err(|e| match e {
            ScenarioError::Parse(p) => ScenarioError::Invalid {
                field: path.display().to_string(),
                reason: p.to_string(),
            },
            other => other,
        })
    }

    /// Checks values that the types cannot.
    ///
    /// # Errors
    /// [`ScenarioError::Invalid`] naming the first bad field.
    pub fn validate(&self) -> Result<(), ScenarioError> {
        if !(self.duration.is_finite() && self.duration > 0.0) {
            return Err(invalid("duration".into(), "must be positive"));
        }
        finite("robot", &self.robot)?;
        finite("trolley", &self.trolley)?;
        finite("return_spot", &self.return_spot)?;
        for (i, d) in self.discs.iter().enumerate() {
            finite(&format!("discs[{i}].centre"), &d.centre)?;
            if !(d.radius.is_finite() && d.radius > 0.0) {
                return Err(invalid(format!("discs[{i}].radius"), "must be positive"));
            }
        }
        for (i, r) in self.rects.iter().enumerate() {
            finite(&format!("rects[{i}].centre"), &r.centre)?;
            finite(&format!("rects[{i}].yaw"), &[r.yaw])?;
            if !r.half.iter().all(|h| h.is_finite() && *h > 0.0) {
                return Err(invalid(format!("rects[{i}].half"), "must be positive"));
            }
        }
        for (i, w) in self.walls.iter().enumerate() {
            finite(&format!("walls[{i}].from"), &w.from)?;
            finite(&format!("walls[{i}].to"), &w.to)?;
            if !(w.thickness.is_finite() && w.thickness > 0.0) {
                return Err(invalid(format!("walls[{i}].thickness"), "must be positive"));
            }
        }
        for (i, p) in self.people.iter().enumerate() {
            if p.waypoints.len() < 2 {
                return Err(invalid(
                    format!("people[{i}].waypoints"),
                    "needs at least two",
                ));
            }
            for (j, w) in p.waypoints.iter().enumerate() {
                finite(&format!("people[{i}].waypoints[{j}]"), w)?;
            }
            if !(p.speed.is_finite() && p.speed > 0.0 && p.speed < 3.0) {
                return Err(invalid(
                    format!("people[{i}].speed"),
                    "must be in (0, 3) m/s",
                ));
            }
            if !(p.delay.is_finite() && p.delay >= 0.0) {
                return Err(invalid(
                    format!("people[{i}].delay"),
                    "must be non-negative",
                ));
            }
        }
        if let Some(push) = &self.events.push_trolley {
            finite("events.push_trolley.by", &push.by)?;
            if !(push.after_dock.is_finite() && push.after_dock >= 0.0) {
                return Err(invalid(
                    "events.push_trolley.after_dock".into(),
                    "must be non-negative",
                ));
            }
        }
        if let Some(b) = &self.events.camera_blackout {
            finite("events.camera_blackout", b)?;
            if b[1] < b[0] {
                return Err(invalid("events.camera_blackout".into(), "end before start"));
            }
        }
        Ok(())
    }

    /// Every static rectangle, walls included.
    #[must_use]
    pub fn all_rects(&self) -> Vec<Rect> {
        let mut out: Vec<Rect> = self
            .rects
            .iter()
            .map(|r| Rect {
                centre: r.centre,
                half: r.half,
                yaw: r.yaw,
            })
            .collect();
        for w in &self.walls {
            let (dx, dy) = (w.to[0] - w.from[0], w.to[1] - w.from[1]);
            out.push(Rect {
                centre: [0.5 * (w.from[0] + w.to[0]), 0.5 * (w.from[1] + w.to[1])],
                half: [0.5 * dx.hypot(dy), 0.5 * w.thickness],
                yaw: dy.atan2(dx),
            });
        }
        out
    }

    /// The world at time 0.
    #[must_use]
    pub fn world(&self) -> World {
        World {
            discs: self
                .discs
                .iter()
                .map(|d| Disc {
                    centre: d.centre,
                    radius: d.radius,
                })
                .collect(),
            rects: self.all_rects(),
            people: self
                .people
                .iter()
                .map(|p| Person::new(p.waypoints.clone(), p.speed, p.delay, p.looped))
                .collect(),
            trolley: pose(self.trolley),
            return_spot: pose(self.return_spot),
            time: 0.0,
        }
    }

    /// A random airport hall for `seed`: a walled hall, pillars, a counter, people crossing the
    /// robot's way to the trolley, the trolley at a random pose with free space behind it.
    #[must_use]
    pub fn random(seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5ce7_a210);
        let (lx, ly) = (26.0, 16.0);
        let robot = [
            1.5,
            uniform(&mut rng, 3.0, ly - 3.0),
            uniform(&mut rng, -0.5, 0.5),
        ];
        let return_spot = [
            2.0,
            if robot[1] > ly / 2.0 { 2.5 } else { ly - 2.5 },
            std::f64::consts::PI,
        ];
        let mut trolley;
        loop {
            trolley = [
                uniform(&mut rng, 11.0, lx - 3.5),
                uniform(&mut rng, 3.5, ly - 3.5),
                uniform(&mut rng, -std::f64::consts::PI, std::f64::consts::PI),
            ];
            // the approach goal (2 m behind) must be inside the hall with room to spare
            let gx = trolley[0] - 2.0 * trolley[2].cos();
            let gy = trolley[1] - 2.0 * trolley[2].sin();
            if (1.5..lx - 1.5).contains(&gx) && (1.5..ly - 1.5).contains(&gy) {
                break;
            }
        }
        let keep_free: Vec<([f64; 2], f64)> = {
            let t = pose(trolley);
            let mut v = vec![
                ([robot[0], robot[1]], 1.8),
                ([return_spot[0], return_spot[1]], 1.8),
                ([trolley[0], trolley[1]], TROLLEY_RADIUS + 1.0),
            ];
            for k in 0..=6 {
                let d = -0.5 - 0.4 * f64::from(k);
                let (x, y) = t.transform_point(d, 0.0);
                v.push(([x, y], 1.2));
            }
            v
        };
        let free = |c: [f64; 2], r: f64| {
            keep_free
                .iter()
                .all(|(p, m)| (c[0] - p[0]).hypot(c[1] - p[1]) > r + m)
        };
        let mut discs = Vec::new();
        let n_discs = rng.random_range(4..=8);
        let mut tries = 0;
        while discs.len() < n_discs && tries < 200 {
            tries += 1;
            let c = [
                uniform(&mut rng, 4.0, lx - 1.5),
                uniform(&mut rng, 1.5, ly - 1.5),
            ];
            let r = uniform(&mut rng, 0.25, 0.6);
            let apart = discs.iter().all(|d: &DiscSpec| {
                (c[0] - d.centre[0]).hypot(c[1] - d.centre[1]) > r + d.radius + 1.6
            });
            if free(c, r) && apart {
                discs.push(DiscSpec {
                    centre: c,
                    radius: r,
                });
            }
        }
        let mut rects = Vec::new();
        for _ in 0..60 {
            let c = [
                uniform(&mut rng, 5.0, lx - 3.0),
                uniform(&mut rng, 2.0, ly - 2.0),
            ];
            let half = [uniform(&mut rng, 0.8, 2.0), uniform(&mut rng, 0.3, 0.5)];
            let yaw = if rng.random::<bool>() {
                0.0
            } else {
                std::f64::consts::FRAC_PI_2
            };
            let rect = Rect {
                centre: c,
                half,
                yaw,
            };
            let clear_of_discs = discs
                .iter()
                .all(|d| rect.distance(d.centre[0], d.centre[1]) > d.radius + 1.6);
            let clear = keep_free
                .iter()
                .all(|(p, m)| rect.distance(p[0], p[1]) > *m + 0.3);
            if clear && clear_of_discs {
                rects.push(RectSpec {
                    centre: c,
                    half,
                    yaw,
                });
                break;
            }
        }
        let walls = vec![
            WallSpec {
                from: [0.0, 0.0],
                to: [lx, 0.0],
                thickness: 0.2,
            },
            WallSpec {
                from: [lx, 0.0],
                to: [lx, ly],
                thickness: 0.2,
            },
            WallSpec {
                from: [lx, ly],
                to: [0.0, ly],
                thickness: 0.2,
            },
            WallSpec {
                from: [0.0, ly],
                to: [0.0, 0.0],
                thickness: 0.2,
            },
        ];
        // people cross the straight line from the robot to the trolley
        let n_people = rng.random_range(3..=6);
        let mut people = Vec::new();
        for _ in 0..n_people {
            let f = uniform(&mut rng, 0.2, 0.8);
            let mid = [
                robot[0] + f * (trolley[0] - robot[0]),
                robot[1] + f * (trolley[1] - robot[1]),
            ];
            let dir = (trolley[1] - robot[1]).atan2(trolley[0] - robot[0])
                + std::f64::consts::FRAC_PI_2
                + uniform(&mut rng, -0.6, 0.6);
            let half = uniform(&mut rng, 3.0, 6.0);
            let clampx = |x: f64| x.clamp(0.8, lx - 0.8);
            let clampy = |y: f64| y.clamp(0.8, ly - 0.8);
            let a = [
                clampx(mid[0] - half * dir.cos()),
                clampy(mid[1] - half * dir.sin()),
            ];
            let b = [
                clampx(mid[0] + half * dir.cos()),
                clampy(mid[1] + half * dir.sin()),
            ];
            let (a, b) = if rng.random::<bool>() { (a, b) } else { (b, a) };
            people.push(PersonSpec {
                waypoints: vec![a, b],
                speed: uniform(&mut rng, 1.0, 1.4),
                delay: uniform(&mut rng, 0.0, 10.0),
                looped: true,
            });
        }
        Scenario {
            name: format!("random-{seed}"),
            duration: 240.0,
            robot,
            trolley,
            return_spot,
            discs,
            rects,
            walls,
            people,
            events: Events::default(),
        }
    }
}

fn pose(p: [f64; 3]) -> PlanarPose {
    PlanarPose::new(p[0], p[1], p[2])
}

#[cfg(test)]
mod tests {
    use super::*;

    const MINIMAL: &str = r#"
name = "t"
robot = [0.0, 0.0, 0.0]
trolley = [5.0, 0.0, 0.0]
return_spot = [0.0, 2.0, 0.0]
[[discs]]
centre = [2.0, 2.0]
radius = 0.3
"#;

    #[test]
    fn minimal_file_parses_with_defaults() {
        let s = Scenario::from_toml(MINIMAL).unwrap();
        assert_eq!(s.duration, 150.0);
        assert_eq!(s.discs.len(), 1);
        assert!(s.people.is_empty());
    }

    #[test]
    fn malformed_files_name_the_field() {
        let missing = MINIMAL.replace("radius = 0.3", "");
        let e = Scenario::from_toml(&missing).unwrap_err().to_string();
        assert!(e.contains("radius"), "{e}");
        let typo = MINIMAL.replace("radius = 0.3", "radius = 0.3\nradios = 1.0");
        let e = Scenario::from_toml(&typo).unwrap_err().to_string();
        assert!(e.contains("radios"), "{e}");
        let wrong_type = MINIMAL.replace("trolley = [5.0, 0.0, 0.0]", "trolley = \"here\"");
        let e = Scenario::from_toml(&wrong_type).unwrap_err().to_string();
        assert!(e.contains("trolley"), "{e}");
        let negative = MINIMAL.replace("radius = 0.3", "radius = -0.3");
        let e = Scenario::from_toml(&negative).unwrap_err().to_string();
        assert!(e.contains("discs[0].radius"), "{e}");
    }

    #[test]
    fn random_scenarios_are_deterministic_and_valid() {
        for seed in 0..20 {
            let a = Scenario::random(seed);
            assert_eq!(a, Scenario::random(seed));
            a.validate().unwrap();
            assert!(a.people.len() >= 3);
        }
    }
}
