//! The braking-distance speed governor between the NMPC and the base.
//!
//! The generated problems model the base as a kinematic unicycle whose speed and turn rate are
//! inputs (as in the paper), so the NMPC believes the robot can stop at once. The base cannot:
//! it follows a command at its acceleration limits. Driving at 1 m/s it needs half a metre to
//! stop, and an NMPC that keeps its obstacle CBFs in the model can still run the real base into
//! an obstacle (seen with AMCL's pose errors: `docs/mission.md`, "The braking-distance governor").
//!
//! The governor applies the admissibility condition of the dynamic window approach (Fox,
//! Burgard & Thrun 1997: a velocity is admissible when braking at the limits from it stops the
//! robot before any obstacle) to the command of every control period: it simulates the period
//! (the base ramping from its measured velocity towards the command) followed by braking to a
//! stop, and scales the command `(v, w)` down, keeping its curvature, to the largest share for
//! which the footprint comes no nearer an obstacle than the margin, or, when the robot is
//! already nearer than that, no nearer than it is (to within 2 mm, down to a hard margin:
//! sliding along a wall of scan points passes from one point to the next). People count where
//! they are now: the governor keeps the robot's own motion from running into them (a standing
//! person is the common case); where they will be is the NMPC's prediction, since stopping does
//! not keep a walking person away.

use super::planner::ObstacleDisc;

/// Governor settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GovernorConfig {
    /// Deceleration the base brakes with (m/s^2): its acceleration limit
    /// (`sim::model::BaseParams::a_max`).
    pub decel: f64,
    /// Angular deceleration the base brakes with (rad/s^2): its angular acceleration limit
    /// (`sim::model::BaseParams::alpha_max`).
    pub angular_decel: f64,
    /// Clearance kept to obstacles after the braking (m) ...
    pub margin: f64,
    /// ... of which a robot already inside it may give up all but this much (m), a few
    /// millimetres per period; a robot nearer still may come no nearer.
    pub hard_margin: f64,
    /// Control period (s): how long the command is applied before the braking starts.
    pub period: f64,
}

impl Default for GovernorConfig {
    fn default() -> Self {
        Self {
            decel: 1.0,
            angular_decel: 2.0,
            margin: 0.05,
            hard_margin: 0.02,
            period: 0.1,
        }
    }
}

impl GovernorConfig {
    /// Whether the settings are usable: positive, finite decelerations and period, finite
    /// margins with `0 <= hard_margin <= margin`.
    #[must_use]
    pub fn is_valid(&self) -> bool {
        let positive = |v: f64| v.is_finite() && v > 0.0;
        positive(self.decel)
            && positive(self.angular_decel)
            && positive(self.period)
            && self.margin.is_finite()
            && self.hard_margin >= 0.0
            && self.hard_margin <= self.margin
    }
}

/// A disc of the robot's footprint: its centre `offset` metres ahead of the robot's centre,
/// and its radius (m).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FootprintDisc {
    /// Distance ahead of the robot's centre (m).
    pub offset: f64,
    /// Radius (m).
    pub radius: f64,
}

/// Integration step of the braking check (s).
const CHECK_STEP: f64 = 0.02;
/// How much nearer than it is an obstacle inside the margin may come in one period (m).
const SLIDE_TOLERANCE: f64 = 0.002;
/// Bisection steps on the command's share: 1/2048 of it.
const BISECTION_STEPS: usize = 11;

/// The command `cmd = (v, w)`, scaled down so that the base, now at `pose = (x, y, heading)`
/// with the measured `velocity = (v, w)`, can still brake to a stop clear of every obstacle
/// as it is now (see the module documentation). Returns the command and whether it was scaled.
///
/// A non-finite pose, velocity or command gives the braking command `(0, 0)` (scaled);
/// obstacles with non-finite figures are ignored, as the planner ignores them.
#[must_use]
pub fn govern(
    config: &GovernorConfig,
    pose: &[f64; 3],
    velocity: [f64; 2],
    cmd: [f64; 2],
    footprint: &[FootprintDisc],
    obstacles: &[ObstacleDisc],
) -> ([f64; 2], bool) {
    if !pose
        .iter()
        .chain(&velocity)
        .chain(&cmd)
        .all(|v| v.is_finite())
    {
        return ([0.0, 0.0], true);
    }
    // what the footprint can reach before it stops: a bound on the path's length plus its extent
    let fastest = velocity[0].abs().max(cmd[0].abs());
    let travel = fastest * (config.period + fastest / config.decel);
    let extent = footprint
        .iter()
        .map(|d| d.offset.abs() + d.radius)
        .fold(0.0, f64::max);
    let reach = travel + extent + config.margin;
    let near: Vec<ObstacleDisc> = obstacles
        .iter()
        .filter(|o| {
            o.radius.is_finite()
                && o.centre.iter().all(|c| c.is_finite())
                && (o.centre[0] - pose[0]).hypot(o.centre[1] - pose[1]) - o.radius <= reach
        })
        .copied()
        .collect();
    if near.is_empty() {
        return (cmd, false);
    }
    let floor = clearance_floor(config, least_clearance(pose, footprint, &near));
    let path =
        |share: f64| braking_path_clearance(config, pose, velocity, share, cmd, footprint, &near);
    let room = |share: f64| path(share) - floor;
    let admissible = |share: f64| room(share) >= 0.0;
    if admissible(1.0) {
        return (cmd, false);
    }
    if !admissible(0.0) {
        // no share stops clear (the obstacles are points that move along a wall, or the robot
        // was already too fast): the share whose path keeps the most room, the least on ties
        let best = [0.0, 0.25, 0.5, 0.75, 1.0]
            .into_iter()
            .map(|share| (share, room(share)))
            .fold(
                (0.0, f64::NEG_INFINITY),
                |a, b| if b.1 > a.1 { b } else { a },
            );
        return ([best.0 * cmd[0], best.0 * cmd[1]], true);
    }
    // the largest admissible share between 0 (the hardest braking) and the whole command
    let (mut lo, mut hi) = (0.0, 1.0);
    for _ in 0..BISECTION_STEPS {
        let mid = 0.5 * (lo + hi);
        if admissible(mid) {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    ([lo * cmd[0], lo * cmd[1]], true)
}

/// The least clearance an admissible command keeps, for a footprint `now` metres from the
/// nearest obstacle: the margin, or what it has now less the sliding tolerance, but not less
/// than the hard margin, or than what it has now.
fn clearance_floor(config: &GovernorConfig, now: f64) -> f64 {
    (now.min(config.margin) - SLIDE_TOLERANCE).max(now.min(config.hard_margin))
}

/// The footprint's least clearance to `obstacles` at `pose` (m).
fn least_clearance(
    pose: &[f64; 3],
    footprint: &[FootprintDisc],
    obstacles: &[ObstacleDisc],
) -> f64 {
    let (c, s) = (pose[2].cos(), pose[2].sin());
    footprint
        .iter()
        .flat_map(|d| {
            let (cx, cy) = (pose[0] + d.offset * c, pose[1] + d.offset * s);
            obstacles
                .iter()
                .map(move |o| (cx - o.centre[0]).hypot(cy - o.centre[1]) - o.radius - d.radius)
        })
        .fold(f64::INFINITY, f64::min)
}

/// The footprint's least clearance to `obstacles` (m) while `share * cmd` is applied for one
/// period from `velocity` and the base then brakes to a stop.
fn braking_path_clearance(
    config: &GovernorConfig,
    pose: &[f64; 3],
    velocity: [f64; 2],
    share: f64,
    cmd: [f64; 2],
    footprint: &[FootprintDisc],
    obstacles: &[ObstacleDisc],
) -> f64 {
    let limits = [config.decel, config.angular_decel];
    let toward =
        |from: f64, to: f64, limit: f64, dt: f64| from + (to - from).clamp(-limit * dt, limit * dt);
    // the period, the velocity ramping towards the command; then both rates braking to zero
    let target = [share * cmd[0], share * cmd[1]];
    let end = [0, 1].map(|i| toward(velocity[i], target[i], limits[i], config.period));
    let stop_time = (end[0].abs() / limits[0]).max(end[1].abs() / limits[1]);
    let [mut x, mut y, mut th] = *pose;
    let mut vel = velocity;
    let mut least = f64::INFINITY;
    for (duration, goal) in [(config.period, target), (stop_time, [0.0, 0.0])] {
        let steps = (duration / CHECK_STEP).ceil().max(1.0);
        let dt = duration / steps;
        for _ in 0..steps as usize {
            let next = [0, 1].map(|i| toward(vel[i], goal[i], limits[i], dt));
            let ds = 0.5 * (vel[0] + next[0]) * dt;
            let dth = 0.5 * (vel[1] + next[1]) * dt;
            x += ds * (th + 0.5 * dth).cos();
            y += ds * (th + 0.5 * dth).sin();
            th += dth;
            vel = next;
            least = least.min(least_clearance(&[x, y, th], footprint, obstacles));
        }
    }
    least
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::perception::PlanarPose;
    use crate::sim::model::{Base, BaseParams};

    const ROBOT: [FootprintDisc; 1] = [FootprintDisc {
        offset: 0.0,
        radius: 0.35,
    }];

    /// The robot's disc and the carried trolley's.
    const CARRYING: [FootprintDisc; 2] = [
        ROBOT[0],
        FootprintDisc {
            offset: 0.8,
            radius: 0.55,
        },
    ];

    /// [`govern`] with the default settings for the robot's disc at the origin, heading along x.
    fn at_origin(
        velocity: [f64; 2],
        cmd: [f64; 2],
        obstacles: &[ObstacleDisc],
    ) -> ([f64; 2], bool) {
        govern(
            &GovernorConfig::default(),
            &[0.0; 3],
            velocity,
            cmd,
            &ROBOT,
            obstacles,
        )
    }

    fn wall_post(x: f64) -> ObstacleDisc {
        ObstacleDisc {
            centre: [x, 0.0],
            radius: 0.2,
            velocity: [0.0, 0.0],
        }
    }

    /// A base at its acceleration limit, without noise, driven at full speed towards `post`
    /// for `seconds`, the command governed or not: its clearance to the post when it first
    /// slowed to a crawl (5 cm/s) after driving fast, and its smallest clearance.
    fn drive_at(post: &ObstacleDisc, governed: bool, seconds: f64) -> (f64, f64) {
        let params = BaseParams {
            gain_error: 0.0,
            velocity_noise: 0.0,
            ..BaseParams::default()
        };
        let config = GovernorConfig {
            decel: params.a_max,
            ..GovernorConfig::default()
        };
        let mut base = Base::new(params, PlanarPose::new(0.0, 0.0, 0.0), 1);
        let mut min_clearance = f64::INFINITY;
        let mut first_rest = f64::NAN;
        for _ in 0..(seconds / config.period).round() as usize {
            let p = base.pose;
            let pose = [p.x, p.y, p.theta];
            let mut cmd = [1.0, 0.0];
            if governed {
                cmd = govern(&config, &pose, [base.v, base.w], cmd, &ROBOT, &[*post]).0;
            }
            for _ in 0..10 {
                base.step(cmd, config.period / 10.0);
                let d = (base.pose.x - post.centre[0]).hypot(base.pose.y - post.centre[1]);
                min_clearance = min_clearance.min(d - post.radius - ROBOT[0].radius);
            }
            if base.v < 0.05 && base.pose.x > 1.0 && first_rest.is_nan() {
                first_rest = min_clearance;
            }
        }
        (first_rest, min_clearance)
    }

    #[test]
    fn the_default_decelerations_are_the_simulated_bases_limits() {
        assert_eq!(GovernorConfig::default().decel, BaseParams::default().a_max);
        assert_eq!(
            GovernorConfig::default().angular_decel,
            BaseParams::default().alpha_max
        );
        assert!(GovernorConfig::default().is_valid());
        let bad = GovernorConfig {
            decel: 0.0,
            ..GovernorConfig::default()
        };
        assert!(!bad.is_valid());
    }

    #[test]
    fn a_base_driven_at_an_obstacle_stops_short_of_it_only_when_governed() {
        let post = wall_post(3.0);
        let (_, free) = drive_at(&post, false, 5.0);
        assert!(free < 0.0, "the ungoverned base hits the post: {free}");
        let config = GovernorConfig::default();
        let (stop, pushed) = drive_at(&post, true, 20.0);
        assert!(
            stop >= config.margin - 0.01 && stop < config.margin + 0.05,
            "the governed base stops at the margin: {stop}"
        );
        // pushed on against the post, it creeps no nearer than the hard margin
        assert!(
            pushed >= config.hard_margin - 0.002 && pushed <= stop,
            "and stays out of the hard margin: {pushed}"
        );
    }

    #[test]
    fn commands_with_room_to_brake_pass_unchanged() {
        let far = [wall_post(3.0)];
        let (cmd, capped) = at_origin([0.5, 0.0], [1.0, 0.3], &far);
        assert_eq!((cmd, capped), ([1.0, 0.3], false));
        // driving away from a post right behind
        let behind = [wall_post(-0.6)];
        let (cmd, capped) = at_origin([0.2, 0.0], [0.8, 0.0], &behind);
        assert_eq!((cmd, capped), ([0.8, 0.0], false));
        // a person walking up from behind is the NMPC's business, one ahead the governor's too
        let person = |x: f64| {
            [ObstacleDisc {
                velocity: [0.5, 0.0],
                ..wall_post(x)
            }]
        };
        let (_, capped) = at_origin([0.3, 0.0], [0.3, 0.0], &person(-0.6));
        assert!(!capped);
        let (cmd, capped) = at_origin([1.0, 0.0], [1.0, 0.0], &person(0.9));
        assert!(capped && cmd[0] == 0.0, "{cmd:?}");
    }

    #[test]
    fn the_cap_leaves_just_enough_room_to_brake() {
        let post = [wall_post(1.6)];
        // 1.05 m of room: braking from 1 m/s takes 0.5 m, so the command is kept
        let (cmd, capped) = at_origin([1.0, 0.0], [1.0, 0.0], &post);
        assert!(!capped, "{cmd:?}");
        // 0.45 m of room at 1 m/s: even the hardest braking (0.5 m) is not enough
        let post = [wall_post(1.0)];
        let (cmd, capped) = at_origin([1.0, 0.0], [1.0, 0.0], &post);
        assert!(capped);
        assert_eq!(cmd, [0.0, 0.0]);
        // at 0.8 m/s, 0.45 m of room: holding the speed for a period and braking takes 0.4 m
        let (cmd, capped) = at_origin([0.8, 0.0], [1.0, 0.0], &post);
        assert!(capped);
        assert!((cmd[0] - 0.8).abs() < 0.02, "{cmd:?}");
        let (ok, _) = at_origin([0.8, 0.0], cmd, &post);
        assert_eq!(ok, cmd, "the capped command is admissible itself");
    }

    #[test]
    fn inside_the_margin_the_robot_may_back_away_but_not_close_in() {
        // 0.02 m from the post
        let post = [wall_post(0.57)];
        let (cmd, capped) = at_origin([0.2, 0.0], [0.3, 0.0], &post);
        assert!(capped);
        assert!(cmd[0] < 0.01, "{cmd:?}");
        let (cmd, capped) = at_origin([0.0, 0.0], [-0.3, 0.0], &post);
        assert_eq!((cmd, capped), ([-0.3, 0.0], false));
    }

    #[test]
    fn the_carried_trolley_disc_counts_and_reversing_is_checked_behind() {
        let config = GovernorConfig::default();
        let footprint = CARRYING;
        // 0.6 m beyond the robot disc but only 0.05 m beyond the trolley disc
        let post = [wall_post(1.6)];
        let (_, capped) = at_origin([0.5, 0.0], [0.5, 0.0], &post);
        assert!(!capped);
        let (cmd, capped) = govern(
            &config,
            &[0.0, 0.0, 0.0],
            [0.5, 0.0],
            [0.5, 0.0],
            &footprint,
            &post,
        );
        assert!(capped && cmd[0] == 0.0, "{cmd:?}");
        // reversing at 0.3 m/s towards a post 0.1 m behind
        let behind = [wall_post(-0.65)];
        let (cmd, capped) = at_origin([-0.3, 0.0], [-0.3, 0.0], &behind);
        assert!(capped && cmd[0] > -0.3 && cmd[0] <= 0.0, "{cmd:?}");
    }

    #[test]
    fn turning_the_carried_trolley_into_an_obstacle_is_slowed_the_other_way_not() {
        let config = GovernorConfig::default();
        let footprint = CARRYING;
        // a post 6 cm to the left of the trolley disc
        let post = [ObstacleDisc {
            centre: [0.8, 0.81],
            ..wall_post(0.0)
        }];
        let (cmd, capped) = govern(
            &config,
            &[0.0; 3],
            [0.0, 0.0],
            [0.0, 1.0],
            &footprint,
            &post,
        );
        assert!(capped && cmd[1] >= 0.0 && cmd[1] < 0.3, "{cmd:?}");
        let (ok, _) = govern(&config, &[0.0; 3], [0.0, 0.0], cmd, &footprint, &post);
        assert_eq!(ok, cmd, "the scaled command is admissible itself");
        let (cmd, capped) = govern(
            &config,
            &[0.0; 3],
            [0.0, 0.0],
            [0.0, -1.0],
            &footprint,
            &post,
        );
        assert_eq!((cmd, capped), ([0.0, -1.0], false));
        // a scaled command keeps its curvature
        let (cmd, capped) = govern(
            &config,
            &[0.0; 3],
            [0.3, 0.0],
            [0.6, 0.6],
            &footprint,
            &post,
        );
        assert!(capped && (cmd[0] - cmd[1]).abs() < 1e-12, "{cmd:?}");
    }

    #[test]
    fn when_no_share_stops_clear_the_one_keeping_the_most_room_is_taken() {
        let config = GovernorConfig::default();
        // a wall point ahead on the left, too near to stop short of at 0.6 m/s
        let point = [ObstacleDisc {
            centre: [0.45, 0.3],
            radius: 0.02,
            velocity: [0.0, 0.0],
        }];
        // turning away (slower) keeps more room than braking straight on
        let (cmd, capped) = at_origin([0.6, 0.0], [0.6, -1.0], &point);
        assert!(capped && cmd[0] > 0.0 && cmd[1] < 0.0, "{cmd:?}");
        let room = |c: [f64; 2]| {
            braking_path_clearance(&config, &[0.0; 3], [0.6, 0.0], 1.0, c, &ROBOT, &point)
                - clearance_floor(&config, least_clearance(&[0.0; 3], &ROBOT, &point))
        };
        assert!(room(cmd) < 0.0 && room(cmd) > room([0.0, 0.0]), "{cmd:?}");
        // turning towards it keeps less: the hardest braking
        let (cmd, capped) = at_origin([0.6, 0.0], [0.6, 1.0], &point);
        assert_eq!((cmd, capped), ([0.0, 0.0], true));
    }

    #[test]
    fn non_finite_input_brakes() {
        let config = GovernorConfig::default();
        let post = [wall_post(3.0)];
        for (pose, velocity, cmd) in [
            ([f64::NAN, 0.0, 0.0], [0.0, 0.0], [1.0, 0.0]),
            ([0.0, 0.0, 0.0], [f64::INFINITY, 0.0], [1.0, 0.0]),
            ([0.0, 0.0, 0.0], [0.0, f64::NAN], [1.0, 0.0]),
            ([0.0, 0.0, 0.0], [0.0, 0.0], [f64::NAN, 0.0]),
        ] {
            assert_eq!(
                govern(&config, &pose, velocity, cmd, &ROBOT, &post),
                ([0.0, 0.0], true)
            );
        }
        let junk = [ObstacleDisc {
            centre: [f64::NAN, 0.0],
            ..wall_post(0.0)
        }];
        let (cmd, capped) = at_origin([0.0, 0.0], [1.0, 0.0], &junk);
        assert_eq!((cmd, capped), ([1.0, 0.0], false));
    }
}
