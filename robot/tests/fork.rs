//! The fork controller against the simulated fork: positions, grasp decisions over randomised
//! trials, jam detection latency and one test per fault.

use robot::control::fork::{
    EncoderFaultKind, ForkCommand, ForkConfig, ForkConfigError, ForkController, ForkEvent,
    ForkFault, ForkGeometry, ForkPlant, ForkPlantParams, ForkState, ForkTarget, randomized_plant,
    run_lift_trial,
};

fn controller() -> ForkController {
    ForkController::new(ForkConfig::for_geometry(&ForkGeometry::REFERENCE)).unwrap()
}

/// Runs until an event, a fault or `max_steps`.
fn run_until_event(
    plant: &mut ForkPlant,
    ctl: &mut ForkController,
    max_steps: usize,
) -> Result<Option<ForkEvent>, ForkFault> {
    let dt = ctl.config().dt;
    for _ in 0..max_steps {
        let out = ctl.step(plant.read_encoder())?;
        plant.step(out.voltage, dt);
        if out.event.is_some() {
            return Ok(out.event);
        }
    }
    Ok(None)
}

#[test]
fn the_fork_reaches_each_target_and_holds_it() {
    let mut plant = ForkPlant::new(ForkPlantParams::default(), 0.0, 1);
    let mut ctl = controller();
    let config = *ctl.config();
    for (cmd, target, l) in [
        (ForkCommand::Engage, ForkTarget::Engaged, config.l_engaged),
        (ForkCommand::Lower, ForkTarget::Lowered, config.l_lowered),
    ] {
        ctl.command(cmd).unwrap();
        assert_eq!(
            run_until_event(&mut plant, &mut ctl, 600),
            Ok(Some(ForkEvent::Reached(target)))
        );
        assert!((plant.wire_length() - l).abs() < config.tolerance);
        // holding: stays there
        for _ in 0..100 {
            let out = ctl.step(plant.read_encoder()).unwrap();
            plant.step(out.voltage, config.dt);
        }
        assert_eq!(ctl.state(), ForkState::Holding(target));
        assert!((plant.wire_length() - l).abs() < config.tolerance);
    }
}

#[test]
fn grasp_is_decided_correctly_in_randomised_lift_trials() {
    let mut confirmed = 0;
    let mut refused = 0;
    for k in 0..120u64 {
        let trolley = k % 2 == 0;
        let mut plant = randomized_plant(1000 + k, trolley);
        let mut ctl = controller();
        let trial = run_lift_trial(&mut plant, &mut ctl, 12.0);
        assert_eq!(trial.fault, None, "trial {k}");
        if trolley {
            assert!(
                trial.confirmed && !trial.refused && trial.lifted,
                "trial {k}: {trial:?}"
            );
            assert_eq!(ctl.state(), ForkState::Holding(ForkTarget::Lifted));
            assert!(ctl.is_loaded());
            confirmed += 1;
        } else {
            assert!(
                trial.refused && !trial.confirmed && !trial.lifted,
                "trial {k}: {trial:?}"
            );
            assert_eq!(ctl.state(), ForkState::Refused);
            refused += 1;
        }
    }
    assert_eq!((confirmed, refused), (60, 60));
}

#[test]
fn a_jam_is_detected_within_two_tenths_of_a_second() {
    for k in 0..40u64 {
        let mut ctl = controller();
        let after = 0.05 + 0.35 * (k as f64 / 40.0);
        let latency = robot::eval::jam_trial(&mut ctl, 500 + k, k % 2 == 0, after)
            .unwrap_or_else(|| panic!("jam {k} not detected"));
        assert!(latency <= 0.2, "jam {k}: {latency} s");
        assert!(matches!(
            ctl.state(),
            ForkState::Faulted(ForkFault::Blocked { .. })
        ));
    }
}

/// Engaged, then a fault injected at `at` seconds of plant time: the fault the controller returns.
fn fault_after_engage(kind: EncoderFaultKind) -> ForkFault {
    let mut plant = ForkPlant::new(ForkPlantParams::default(), 0.0, 3);
    let mut ctl = controller();
    ctl.command(ForkCommand::Engage).unwrap();
    plant.encoder_fault = Some((0.2, kind));
    match run_until_event(&mut plant, &mut ctl, 1000) {
        Err(f) => f,
        Ok(e) => panic!("no fault, event {e:?}"),
    }
}

#[test]
fn an_encoder_jump_is_a_fault() {
    assert!(
        matches!(fault_after_engage(EncoderFaultKind::Jump(0.02)), ForkFault::EncoderJump { delta } if delta > 0.015)
    );
}

#[test]
fn an_out_of_range_encoder_reading_is_a_fault() {
    assert!(matches!(
        fault_after_engage(EncoderFaultKind::Stuck(0.0)),
        ForkFault::EncoderOutOfRange { reading } if reading == 0.0
    ));
}

#[test]
fn a_non_finite_encoder_reading_is_a_fault() {
    assert_eq!(
        fault_after_engage(EncoderFaultKind::NotANumber),
        ForkFault::EncoderNonFinite
    );
}

#[test]
fn a_blocked_fork_is_a_fault_and_latches() {
    let mut plant = ForkPlant::new(ForkPlantParams::default(), 0.0, 4);
    plant.jam_at = Some(0.0);
    let mut ctl = controller();
    ctl.command(ForkCommand::Engage).unwrap();
    let fault = run_until_event(&mut plant, &mut ctl, 100).unwrap_err();
    assert!(matches!(fault, ForkFault::Blocked { .. }));
    // latched: motor off, commands refused until reset
    assert_eq!(ctl.step(plant.read_encoder()), Err(fault));
    assert_eq!(ctl.command(ForkCommand::Lift), Err(ForkFault::Latched));
    ctl.command(ForkCommand::Reset).unwrap();
    assert_eq!(ctl.state(), ForkState::Idle);
    assert_eq!(ctl.step(plant.read_encoder()).unwrap().voltage, 0.0);
}

#[test]
fn a_move_that_cannot_finish_times_out() {
    // a supply so weak the fork creeps: it never blocks (it moves) but never arrives in time
    let params = ForkPlantParams {
        supply_scale: 0.06,
        ..ForkPlantParams::default()
    };
    let mut plant = ForkPlant::new(params, 0.0, 5);
    let config = ForkConfig {
        timeout: 1.0,
        block_voltage: 20.0,
        ..ForkConfig::for_geometry(&ForkGeometry::REFERENCE)
    };
    let mut ctl = ForkController::new(config).unwrap();
    ctl.command(ForkCommand::Engage).unwrap();
    assert_eq!(
        run_until_event(&mut plant, &mut ctl, 300),
        Err(ForkFault::Timeout)
    );
}

#[test]
fn inconsistent_settings_are_rejected() {
    let good = ForkConfig::for_geometry(&ForkGeometry::REFERENCE);
    let swapped = ForkConfig {
        l_engaged: good.l_lifted,
        l_lifted: good.l_engaged,
        ..good
    };
    assert!(matches!(
        ForkController::new(swapped),
        Err(ForkConfigError(_))
    ));
    let bad_dt = ForkConfig { dt: 0.0, ..good };
    assert!(ForkController::new(bad_dt).is_err());
    let nan = ForkConfig {
        kp: f64::NAN,
        ..good
    };
    assert!(ForkController::new(nan).is_err());
    assert!(ForkController::new(good).is_ok());
}

#[test]
fn stop_holds_the_fork_where_it_is() {
    let mut plant = ForkPlant::new(ForkPlantParams::default(), 0.0, 6);
    let mut ctl = controller();
    ctl.command(ForkCommand::Engage).unwrap();
    for _ in 0..15 {
        let out = ctl.step(plant.read_encoder()).unwrap();
        plant.step(out.voltage, ctl.config().dt);
    }
    ctl.command(ForkCommand::Stop).unwrap();
    let held = plant.wire_length();
    for _ in 0..200 {
        let out = ctl.step(plant.read_encoder()).unwrap();
        plant.step(out.voltage, ctl.config().dt);
    }
    assert_eq!(ctl.state(), ForkState::Stopped);
    assert!(
        (plant.wire_length() - held).abs() < 0.004,
        "{} vs {held}",
        plant.wire_length()
    );
}
