//! The link with real processes on loopback: sensors (simulator), encoder, controller,
//! uplink and `fastrlap-trainer serve`, zenoh between them.

use std::time::{Duration, Instant};

use fastrlap_controller::ControllerArgs;
use fastrlap_core::bus::{Bus, BusPublisher, BusSubscriber, Delivery, Topic};
use fastrlap_core::messages::{StepRecord, TelemetryEvent, TelemetryKind, VehicleState};
use fastrlap_e2e::{
    Guarded, LinkedCar, OUTDOOR_D_CHECKPOINTS, StatusWatch, stop, track, wait_for_consumers,
    zero_steps,
};
use fastrlap_encoder::EncoderArgs;
use fastrlap_link::keys;
use fastrlap_link::signing::{ActorSigner, generate};
use fastrlap_link::wire::{self, Kind};
use fastrlap_sensors::SensorsArgs;
use fastrlap_trainer::serve::ServeArgs;
use zenoh::Wait;
use zenoh::qos::CongestionControl;

/// What the test sees on the car's bus.
struct Watch {
    _bus: Bus,
    steps: BusSubscriber<StepRecord>,
    telemetry: BusSubscriber<TelemetryEvent>,
    last_step: Option<u64>,
    step_count: u64,
    events: Vec<TelemetryEvent>,
}

impl Watch {
    fn new(l: &LinkedCar) -> Watch {
        let bus = l.car.bus("test-watch");
        Watch {
            steps: bus.subscriber_with_buffer(256).unwrap(),
            telemetry: bus.subscriber_with_buffer(256).unwrap(),
            _bus: bus,
            last_step: None,
            step_count: 0,
            events: Vec::new(),
        }
    }

    fn drain(&mut self) {
        while let Some(s) = self.steps.receive().unwrap() {
            let step = s.payload().step;
            if self.last_step.is_none_or(|l| step > l) {
                self.last_step = Some(step);
                self.step_count += 1;
            }
        }
        while let Some(e) = self.telemetry.receive().unwrap() {
            self.events.push(*e.payload());
        }
    }

    fn loaded_versions(&self) -> Vec<i64> {
        self.events
            .iter()
            .filter(|e| e.telemetry_kind() == Some(TelemetryKind::ModelLoaded))
            .map(|e| e.index)
            .collect()
    }
}

/// Waits while watching, draining the bus; false if `timeout` passed first, so that the
/// caller can say what it saw.
fn watched(w: &mut Watch, timeout: Duration, mut ok: impl FnMut(&Watch) -> bool) -> bool {
    let start = Instant::now();
    loop {
        w.drain();
        if ok(w) {
            return true;
        }
        if start.elapsed() >= timeout {
            return false;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Each service still running; the first that is not fails the test with its log (a wait
/// for what a dead service would have done would otherwise only time out).
fn still_running(l: &LinkedCar, services: &mut [(&mut Guarded, &str)]) {
    for (child, binary) in services.iter_mut() {
        if let Some(status) = child.try_wait().unwrap() {
            panic!("{binary} exited ({status}); its log:\n{}", l.log(binary));
        }
    }
}

/// The car and its services, started in the order a car boots.
fn start_car(l: &LinkedCar) -> (Guarded, Guarded, Guarded) {
    let actor = l.car.goal_seeking_actor(-0.35, 3.0, 0);
    let cp = l.car.checkpoints(&OUTDOOR_D_CHECKPOINTS);
    let encoder = l.spawn_logged(&l.car.encoder());
    let controller = l.spawn_logged(&l.car.controller(&actor, &cp));
    let uplink = l.uplink();
    (encoder, controller, uplink)
}

/// After the car stops: the trainer has every step the controller published, once.
fn every_step_arrived_once(l: &LinkedCar, w: &mut Watch, status: &mut StatusWatch) {
    std::thread::sleep(Duration::from_millis(500));
    w.drain();
    let last = w.last_step.expect("the controller published steps");
    let s = status.wait_for(Duration::from_secs(60), "every step at the trainer", |s| {
        s.cars[0].through == Some(last)
    });
    let car = &s.cars[0];
    assert_eq!(car.lost, 0, "{car:?}");
    assert_eq!(car.steps, last + 1, "{car:?}");
    let mut stored = l.stored_steps();
    let n = stored.len();
    stored.sort_unstable();
    stored.dedup();
    assert_eq!(stored.len(), n, "a step was stored twice");
    assert_eq!(
        stored,
        (0..=last).collect::<Vec<_>>(),
        "0 lost, 0 duplicated"
    );
}

#[test]
fn the_trainer_gets_every_step_and_the_car_drives_its_signed_actors() {
    let l = LinkedCar::new("link");
    let name = l.car.name.clone();
    let demo = l.car.path("demo");
    l.car.fastrlap(
        &["demo"],
        &[
            "--track",
            &track("outdoor-d"),
            "--out",
            demo.to_str().unwrap(),
        ],
    );
    let cp = l.car.checkpoints(&OUTDOOR_D_CHECKPOINTS);
    let mut trainer = l.trainer(&ServeArgs {
        demo: Some(demo.join("demo.mcap")),
        checkpoints: Some(cp.clone()),
        ..l.trainer_args()
    });
    let mut w = Watch::new(&l);
    let (mut encoder, mut controller, mut uplink) = start_car(&l);
    let mut sensors = l.spawn_logged(&l.car.sensors(&track("outdoor-d")));
    let session = l.session();
    let mut status = StatusWatch::new(&session);

    let mut services = [
        (&mut trainer, "fastrlap-trainer"),
        (&mut encoder, "fastrlap-encoder"),
        (&mut controller, "fastrlap-controller"),
        (&mut uplink, "fastrlap-uplink"),
        (&mut sensors, "fastrlap-sensors"),
    ];

    // The trainer learns and its actors reach the controller.
    let trained = watched(&mut w, Duration::from_secs(240), |w| {
        still_running(&l, &mut services);
        w.loaded_versions().iter().any(|&v| v >= 1)
    });
    assert!(
        trained,
        "timed out waiting for a trained actor; {} steps, uplink log:\n{}",
        w.step_count,
        l.log("fastrlap-uplink")
    );
    assert!(l.log("fastrlap-trainer").contains("demo buffer"));

    // Garbage and forged actors on every key: refused, logged, nobody falls over. The puts
    // block rather than drop under congestion (zenoh's default for a put, and what the
    // fragments of an actor get on a busy machine): a forged actor dropped on its way would
    // never be refused.
    let put = |key: String, payload: Vec<u8>| {
        session
            .put(key, payload)
            .congestion_control(CongestionControl::Block)
            .wait()
            .unwrap()
    };
    let good = wire::encode(Kind::Steps, &zero_steps(&name, 1_000_000..1_000_001), false);
    let mut wrong_version = good.clone();
    wrong_version[4] = 99;
    for key in [
        keys::steps(&name),
        keys::telemetry(&name),
        keys::ack(&name),
        keys::actor(&name),
        keys::TRAINER_STATUS.to_string(),
    ] {
        put(key.clone(), b"\x00\x01random bytes\xff".to_vec());
        put(key.clone(), good[..good.len() / 2].to_vec());
        put(key, wrong_version.clone());
    }
    let onnx = std::fs::read(l.car.goal_seeking_actor(0.0, 1.0, 7)).unwrap();
    let keys_dir = l.car.path("other-keys");
    let (other_key, _) = generate(&keys_dir, "other").unwrap();
    let other = ActorSigner::load(&other_key).unwrap();
    let ours = ActorSigner::load(&l.car.path("keys/actor.key")).unwrap();
    let forged = 1_000_000;
    let mut flipped = ours.release(&name, forged, &onnx);
    let mid = flipped.onnx.len() / 2;
    flipped.onnx[mid] ^= 1;
    let mut unsigned = ours.release(&name, forged, &onnx);
    unsigned.signature.clear();
    for r in [flipped, unsigned, other.release(&name, forged, &onnx)] {
        put(keys::actor(&name), wire::encode(Kind::Actor, &r, false));
    }
    // Both: an actor the trainer sent before the forged ones were read can be loaded first.
    let loaded_before = w.loaded_versions().len();
    let refusals = || l.log("fastrlap-uplink").matches("refused an actor").count();
    let both = watched(&mut w, Duration::from_secs(60), |w| {
        still_running(&l, &mut services);
        w.loaded_versions().len() > loaded_before && refusals() >= 6
    });
    assert!(
        both,
        "timed out waiting for the forged actors refused ({} of 6) and another genuine one \
         loaded (versions loaded {:?}, {loaded_before} before the forged ones); uplink log:\n{}",
        refusals(),
        w.loaded_versions(),
        l.log("fastrlap-uplink")
    );
    still_running(&l, &mut services);
    assert!(
        !w.loaded_versions().contains(&(forged as i64)),
        "a forged actor was loaded"
    );
    let uplink_log = l.log("fastrlap-uplink");
    let refused_actors = uplink_log.matches("refused an actor").count();
    assert!(
        refused_actors >= 6,
        "{refused_actors} actors refused:\n{uplink_log}"
    );
    assert!(
        uplink_log.contains("the signature does not verify"),
        "{uplink_log}"
    );
    assert!(uplink_log.contains("unsigned"), "{uplink_log}");
    assert!(uplink_log.contains("SHA-256"), "{uplink_log}");
    assert!(
        uplink_log.matches("refused a message").count() >= 6,
        "garbage on the ack and status keys: {uplink_log}"
    );
    let trainer_log = l.log("fastrlap-trainer");
    assert!(
        trainer_log.matches("refused a message").count() >= 6,
        "{trainer_log}"
    );
    let models: Vec<String> = std::fs::read_dir(l.car.path("models").join(&name))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(
        !models.iter().any(|m| m.contains(&forged.to_string())),
        "{models:?}"
    );

    stop(sensors, "sensors");
    every_step_arrived_once(&l, &mut w, &mut status);
    stop(uplink, "uplink");
    stop(controller, "controller");
    stop(encoder, "encoder");
    stop(trainer, "trainer");
}

#[test]
fn a_dropped_link_and_a_crashed_uplink_lose_nothing() {
    let l = LinkedCar::new("drop");
    let mut trainer = l.trainer(&ServeArgs {
        updates_per_step: Some(0.2),
        ..l.trainer_args()
    });
    let mut w = Watch::new(&l);
    let (encoder, controller, mut uplink) = start_car(&l);
    let sensors = l.spawn_logged(&l.car.sensors(&track("outdoor-d")));
    let session = l.session();
    let mut status = StatusWatch::new(&session);
    // Past the topic's history: a new subscriber then gets a full one (which, as deep as
    // its queue, once cost the step whose sending connected it).
    let history = <StepRecord as Topic>::HISTORY as u64;
    status.wait_for(Duration::from_secs(180), "steps at the trainer", |s| {
        s.cars[0].through.is_some_and(|t| t >= history + 20)
    });

    // kill -9 the uplink mid-run; its successor replays the spool and the topic's history.
    uplink.kill().unwrap();
    std::thread::sleep(Duration::from_secs(2));
    let mut uplink = l.uplink();
    w.drain();
    let before = w.last_step.unwrap();
    status.wait_for(Duration::from_secs(60), "steps after the crash", |s| {
        s.cars[0].through.is_some_and(|t| t > before + 20)
    });

    // The trainer goes away for 20 s while the car keeps driving.
    trainer.kill().unwrap();
    let down = Instant::now();
    while down.elapsed() < Duration::from_secs(20) {
        w.drain();
        std::thread::sleep(Duration::from_millis(100));
    }
    let during = w.step_count;
    still_running(&l, &mut [(&mut uplink, "fastrlap-uplink")]);
    let trainer = l.trainer(&ServeArgs {
        updates_per_step: Some(0.2),
        ..l.trainer_args()
    });
    w.drain();
    let after_restart = w.last_step.unwrap();
    assert!(
        during > 0 && after_restart > before + 150,
        "the car kept driving"
    );
    status.wait_for(Duration::from_secs(60), "the backlog at the trainer", |s| {
        s.cars[0].through.is_some_and(|t| t >= after_restart)
    });
    stop(sensors, "sensors");
    every_step_arrived_once(&l, &mut w, &mut status);
    let log = l.log("fastrlap-uplink");
    let ready: Vec<&str> = log.lines().filter(|l| l.contains("uplink ready")).collect();
    assert_eq!(ready.len(), 2, "{log}");
    assert!(
        !ready[1].contains("next_step=0 "),
        "the restarted uplink continued from its spool: {}",
        ready[1]
    );
    stop(uplink, "uplink");
    stop(controller, "controller");
    stop(encoder, "encoder");
    stop(trainer, "trainer");
}

#[test]
fn a_lockstep_run_waits_for_the_trainer_and_keeps_its_updates_per_step() {
    let l = LinkedCar::new("pace");
    let ratio = 0.25;
    let trainer = l.trainer(&ServeArgs {
        updates_per_step: Some(ratio),
        ..l.trainer_args()
    });
    let actor = l.car.goal_seeking_actor(-0.35, 3.0, 0);
    let cp = l.car.checkpoints(&OUTDOOR_D_CHECKPOINTS);
    let encoder = l.spawn_logged(&EncoderArgs {
        lockstep: true,
        ..l.car.encoder()
    });
    let controller = l.spawn_logged(&ControllerArgs {
        lockstep: true,
        ..l.car.controller(&actor, &cp)
    });
    let uplink = l.uplink();
    let bus = l.car.bus("test-watch");
    wait_for_consumers(&bus, Duration::from_secs(60));
    let start = Instant::now();
    while bus.subscriber_count::<StepRecord>().unwrap() == 0 {
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "the uplink did not start"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let session = l.session();
    let mut status = StatusWatch::new(&session);
    status.wait_for(Duration::from_secs(60), "the trainer", |_| true);
    let mut sensors = l.spawn_logged(&SensorsArgs {
        lockstep: true,
        wait_for_trainer: true,
        duration: Some(30.0),
        ..l.car.sensors(&track("outdoor-d"))
    });
    // Lockstep alone runs these 300 steps in a second or two; waiting for the trainer,
    // the run goes at the trainer's pace.
    let mut at_end = None;
    let run = Instant::now();
    while at_end.is_none() {
        let s = status.wait_for(Duration::from_secs(60), "status while driving", |_| true);
        if sensors.try_wait().unwrap().is_some() {
            at_end = Some(s);
        }
        assert!(
            run.elapsed() < Duration::from_secs(400),
            "the paced run did not end"
        );
    }
    assert!(sensors.wait().unwrap().success(), "sensors failed");
    let at_end = at_end.unwrap();
    let steps = at_end.cars[0].through.map_or(0, |t| t + 1);
    let owed = ((steps.saturating_sub(40)) as f64 * ratio).floor() as u64;
    // Two batches on their way and the steps a paced trainer may still owe.
    let lead = fastrlap_link::wire::PACED_LEAD_STEPS as f64;
    let slack = ((2.0 * 10.0 + lead) * ratio) as u64 + 2;
    assert!(steps >= 250, "{at_end:?}");
    assert!(
        at_end.updates + slack >= owed,
        "the simulator ran ahead of the trainer: {} updates for {steps} steps (owed {owed})",
        at_end.updates
    );
    // And the trainer keeps to the ratio: no more updates than owed.
    let settled = status.wait_for(Duration::from_secs(60), "the last updates", |s| {
        s.cars[0].caught_up && s.cars[0].through >= at_end.cars[0].through
    });
    let steps = settled.cars[0].through.map_or(0, |t| t + 1);
    let owed = ((steps.saturating_sub(40)) as f64 * ratio).floor() as u64;
    assert!(settled.updates <= owed, "{settled:?}, owed {owed}");
    stop(uplink, "uplink");
    stop(controller, "controller");
    stop(encoder, "encoder");
    stop(trainer, "trainer");
}

/// Waits until the uplink subscribes the steps.
fn wait_for_uplink(bus: &Bus) {
    let start = Instant::now();
    while bus.subscriber_count::<StepRecord>().unwrap() == 0 {
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "the uplink did not subscribe"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Publishes steps `from..to` as a controller would, from `publisher`.
fn publish_steps(publisher: &mut BusPublisher<StepRecord>, from: u64, to: u64) {
    for step in from..to {
        publisher
            .publish(|r, stamp| {
                r.stamp = stamp;
                r.step = step;
                r.flags = if step == from {
                    fastrlap_core::messages::step_flags::EPISODE_START
                } else {
                    0
                };
            })
            .unwrap();
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// A controller that starts afresh (a systemd restart, or the next day) numbers its steps
/// from 0 again: the uplink continues the spool's numbering instead of dropping them as
/// duplicates, and a restarted uplink keeps doing so without spooling the replayed
/// history twice.
#[test]
fn a_controller_numbering_from_zero_again_loses_no_step() {
    let l = LinkedCar::new("renumber");
    let trainer = l.trainer(&ServeArgs {
        updates_per_step: Some(0.0),
        ..l.trainer_args()
    });
    let mut uplink = l.uplink();
    let bus = l.car.bus("test-controller");
    let session = l.session();
    let mut status = StatusWatch::new(&session);
    let through = |status: &mut StatusWatch, last: u64, what: &str| {
        status.wait_for(Duration::from_secs(90), what, |s| {
            s.cars.first().is_some_and(|c| c.through == Some(last))
        });
    };

    let mut first = bus.publisher_with(Delivery::Lossless).unwrap();
    wait_for_uplink(&bus);
    publish_steps(&mut first, 0, 300);
    through(&mut status, 299, "the first controller's 300 steps");
    drop(first);

    let mut second = bus.publisher_with(Delivery::Lossless).unwrap();
    publish_steps(&mut second, 0, 100);
    through(
        &mut status,
        399,
        "the second controller's steps, renumbered",
    );

    // The uplink restarts: the topic's history hands it the second controller's steps
    // again, which it must recognise as spooled.
    stop(uplink, "uplink");
    uplink = l.uplink();
    wait_for_uplink(&bus);
    second.offer_history().unwrap();
    publish_steps(&mut second, 100, 150);
    through(&mut status, 449, "steps after the uplink's restart");

    let mut stored = l.stored_steps();
    let n = stored.len();
    stored.sort_unstable();
    stored.dedup();
    assert_eq!(stored.len(), n, "a step was stored twice");
    assert_eq!(stored, (0..450).collect::<Vec<_>>(), "0 lost, 0 duplicated");
    assert!(
        l.log("fastrlap-uplink")
            .contains("renumbered to continue from 300"),
        "{}",
        l.log("fastrlap-uplink")
    );
    stop(uplink, "uplink");
    stop(trainer, "trainer");
}

/// The newest state's e-stop flag, waiting up to `timeout` for it to read `want`.
fn estop_reads(states: &BusSubscriber<VehicleState>, want: bool, timeout: Duration) -> bool {
    let start = Instant::now();
    let mut now = None;
    while start.elapsed() < timeout {
        while let Some(s) = states.receive().unwrap() {
            now = Some(s.payload().estop != 0);
        }
        if now == Some(want) {
            return true;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    false
}

/// From the trainer's machine the e-stop goes over zenoh, signed: garbage, unsigned,
/// forged, another car's and replayed orders are refused and logged; the trainer's own
/// latch and release (`fastrlap estop --remote`) are obeyed.
#[test]
fn e_stop_orders_over_zenoh_must_be_the_trainers() {
    let l = LinkedCar::new("estop");
    let trainer = l.trainer(&ServeArgs {
        updates_per_step: Some(0.0),
        ..l.trainer_args()
    });
    let uplink = l.uplink();
    let sensors = l.spawn_logged(&SensorsArgs {
        lockstep: false,
        ..l.car.sensors(&track("indoor-c"))
    });
    let bus = l.car.bus("test-estop");
    let states = bus.subscriber::<VehicleState>().unwrap();
    assert!(
        estop_reads(&states, false, Duration::from_secs(60)),
        "no state from the sensors"
    );
    let session = l.session();
    let orders = session
        .declare_subscriber(keys::estop(&l.car.name))
        .wait()
        .unwrap();
    let put = |payload: Vec<u8>| {
        session
            .put(keys::estop(&l.car.name), payload)
            .wait()
            .unwrap()
    };
    let ours = ActorSigner::load(&l.car.path("keys/actor.key")).unwrap();
    let (other_key, _) = generate(&l.car.path("other"), "other").unwrap();
    let other = ActorSigner::load(&other_key).unwrap();
    let unsigned = wire::EstopOrder {
        signature: Vec::new(),
        ..ours.estop(&l.car.name, true, "unsigned")
    };
    let mut changed = ours.estop(&l.car.name, false, "release");
    changed.latch = true;
    let bad: Vec<Vec<u8>> = [
        unsigned,
        other.estop(&l.car.name, true, "forged"),
        ours.estop("someone-else", true, "another car's"),
        changed,
    ]
    .iter()
    .map(|o| wire::encode(Kind::Estop, o, false))
    .chain([b"\x00garbage".to_vec()])
    .collect();
    // Sent again until the uplink (connecting to the trainer meanwhile) has seen them all.
    let refusals = || {
        l.log("fastrlap-uplink")
            .matches("refused an e-stop order")
            .count()
    };
    let start = Instant::now();
    while refusals() < bad.len() {
        assert!(
            start.elapsed() < Duration::from_secs(90),
            "{} refusals logged:\n{}",
            refusals(),
            l.log("fastrlap-uplink")
        );
        for payload in &bad {
            put(payload.clone());
        }
        std::thread::sleep(Duration::from_millis(500));
    }
    assert!(
        estop_reads(&states, false, Duration::from_secs(1)),
        "a refused order latched the e-stop"
    );

    // The trainer's own orders, as a person sends them from its machine.
    let estop = |extra: &[&str]| {
        let out = std::process::Command::new(fastrlap_e2e::bin("fastrlap"))
            .args(["estop", "--remote", "--car", &l.car.name])
            .args(["--config", l.car.config.to_str().unwrap()])
            .args(["--connect", &l.endpoint, "--timeout-s", "30"])
            .args(extra)
            .output()
            .expect("fastrlap estop --remote");
        assert!(
            out.status.success(),
            "fastrlap estop --remote {extra:?}: {}\nthe uplink's log:\n{}",
            String::from_utf8_lossy(&out.stderr),
            l.log("fastrlap-uplink")
        );
    };
    estop(&["--why", "test"]);
    assert!(
        estop_reads(&states, true, Duration::from_secs(5)),
        "the trainer's latch did not latch"
    );
    let latch = std::iter::from_fn(|| orders.try_recv().ok().flatten())
        .map(|s| s.payload().to_bytes().to_vec())
        .find(|p| {
            wire::decode::<wire::EstopOrder>(Kind::Estop, p)
                .is_ok_and(|o| o.latch && o.why == "test")
        })
        .expect("the latch order on the key");
    estop(&["--release"]);
    assert!(
        estop_reads(&states, false, Duration::from_secs(5)),
        "the trainer's release did not release"
    );
    // A recorded latch played again is refused.
    put(latch);
    std::thread::sleep(Duration::from_secs(1));
    assert!(
        estop_reads(&states, false, Duration::from_secs(1)),
        "a replayed order latched the e-stop"
    );
    assert!(
        l.log("fastrlap-uplink")
            .contains("not newer than the last order accepted")
    );
    stop(sensors, "sensors");
    stop(uplink, "uplink");
    stop(trainer, "trainer");
}
