//! The online loop's fault handling, timing modes, safety and telemetry,
//! with small stand-in parts.

use std::cell::RefCell;
use std::rc::Rc;
use std::time::Duration;

use controller::adapters::{MtrnnPolicy, NextageSafety, ScriptedInstructions};
use controller::*;

/// Shared robot log: every accepted command.
#[derive(Default)]
struct Log {
    commands: Vec<Command>,
    rejected: usize,
}

struct FakeRobot {
    state: RobotState,
    log: Rc<RefCell<Log>>,
    reject_every: Option<usize>,
    calls: usize,
}

impl FakeRobot {
    fn new(joints: usize, log: Rc<RefCell<Log>>) -> Self {
        Self {
            state: RobotState {
                joints: vec![0.0; joints],
                grippers: vec![0.0; 2],
            },
            log,
            reject_every: None,
            calls: 0,
        }
    }
}

impl Robot for FakeRobot {
    fn read(&mut self) -> Result<RobotState, DeviceError> {
        Ok(self.state.clone())
    }
    fn command(&mut self, c: &Command) -> Result<(), CommandError> {
        self.calls += 1;
        if let Some(k) = self.reject_every {
            if self.calls.is_multiple_of(k) {
                self.log.borrow_mut().rejected += 1;
                return Err(CommandError::Rejected("busy".into()));
            }
        }
        self.state.joints = c.joints.clone();
        self.state.grippers = c.grippers.clone();
        self.log.borrow_mut().commands.push(c.clone());
        Ok(())
    }
}

/// A camera whose frames go missing on chosen steps, and which can make
/// each capture take time on a manual clock.
struct FakeCamera {
    step: usize,
    missing: Vec<usize>,
    clock: Option<(ManualClock, Duration)>,
}

impl Camera for FakeCamera {
    fn capture(&mut self) -> Result<Option<Image>, DeviceError> {
        let s = self.step;
        self.step += 1;
        if let Some((c, d)) = &self.clock {
            c.advance(*d);
        }
        if self.missing.contains(&s) {
            return Ok(None);
        }
        Image::new(4, 4, vec![(s % 250) as u8; 48]).map(Some)
    }
}

struct MeanEncoder(usize);

impl FeatureEncoder for MeanEncoder {
    fn dim(&self) -> usize {
        self.0
    }
    fn encode(&mut self, i: &Image, out: &mut [f32]) -> Result<(), DeviceError> {
        let m = i.data.iter().map(|&v| v as f32).sum::<f32>() / (255.0 * i.data.len() as f32);
        out.iter_mut().for_each(|o| *o = m);
        Ok(())
    }
}

/// A policy that moves every joint by +0.01 per step, or emits NaN at a
/// chosen step.
struct Drift {
    width: usize,
    nan_at: Option<usize>,
    t: usize,
}

impl Policy for Drift {
    fn width(&self) -> usize {
        self.width
    }
    fn reset(&mut self) -> Result<(), DeviceError> {
        self.t = 0;
        Ok(())
    }
    fn step(&mut self, x: &[f32], _: &[f32]) -> Result<Vec<f32>, DeviceError> {
        self.t += 1;
        let mut y: Vec<f32> = x.iter().map(|v| v + 0.01).collect();
        if Some(self.t) == self.nan_at {
            y[3] = f32::NAN;
        }
        Ok(y)
    }
    fn snapshot(&self) -> Vec<f64> {
        vec![self.t as f64]
    }
    fn restore(&mut self, s: &[f64]) -> Result<(), DeviceError> {
        self.t = s[0] as usize;
        Ok(())
    }
    fn probes(&self) -> Vec<(String, Vec<f32>)> {
        vec![("t".into(), vec![self.t as f32])]
    }
}

struct Zeros(usize);

impl InstructionSource for Zeros {
    fn width(&self) -> usize {
        self.0
    }
    fn instruction(&mut self, _: usize) -> Result<Vec<f32>, SourceError> {
        Ok(vec![0.0; self.0])
    }
}

fn nextage_safety(max_step: f64) -> Box<dyn Safety> {
    Box::new(NextageSafety::new(
        nextage::Nextage::bundled().unwrap(),
        max_step,
    ))
}

type Ctl<I> = Controller<FakeCamera, MeanEncoder, Drift, FakeRobot, I, ManualClock>;

fn build<I: InstructionSource>(
    camera: FakeCamera,
    policy: Drift,
    robot: FakeRobot,
    source: I,
    clock: ManualClock,
    config: ControllerConfig,
) -> Ctl<I> {
    Controller::new(
        camera,
        MeanEncoder(10),
        policy,
        robot,
        source,
        clock,
        Box::new(Identity),
        nextage_safety(0.05),
        config,
    )
    .unwrap()
}

fn camera() -> FakeCamera {
    FakeCamera {
        step: 0,
        missing: Vec::new(),
        clock: None,
    }
}

fn drift() -> Drift {
    Drift {
        width: 27,
        nan_at: None,
        t: 0,
    }
}

#[test]
fn a_missing_frame_reuses_the_last_one_up_to_the_limit() {
    let log = Rc::new(RefCell::new(Log::default()));
    let cam = FakeCamera {
        missing: vec![3, 4, 7],
        ..camera()
    };
    let mut c = build(
        cam,
        drift(),
        FakeRobot::new(12, log.clone()),
        Zeros(3),
        ManualClock::new(),
        ControllerConfig::default(),
    );
    let r = c.run(10).unwrap();
    assert_eq!(r.steps, 10);
    assert_eq!(r.faults.frames_reused, 3);
    let rec = c.telemetry().records();
    assert!(rec[3].frame_reused && rec[4].frame_reused && !rec[5].frame_reused);
    // Reused frames give the same features as the last real one.
    assert_eq!(rec[3].input[14], rec[2].input[14]);

    // Beyond the limit the run stops with an error that says so.
    let cam = FakeCamera {
        missing: vec![2, 3, 4, 5],
        ..camera()
    };
    let mut c = build(
        cam,
        drift(),
        FakeRobot::new(12, log),
        Zeros(3),
        ManualClock::new(),
        ControllerConfig::default(),
    );
    let e = c.run(10).unwrap_err();
    assert!(
        matches!(
            e,
            ControlError::NoFrame {
                step: 5,
                missing: 4,
                limit: 3
            }
        ),
        "{e}"
    );
    // A first frame that never came is an error at once.
    let cam = FakeCamera {
        missing: vec![0],
        ..camera()
    };
    let log = Rc::new(RefCell::new(Log::default()));
    let mut c = build(
        cam,
        drift(),
        FakeRobot::new(12, log),
        Zeros(3),
        ManualClock::new(),
        ControllerConfig::default(),
    );
    assert!(matches!(
        c.step().unwrap_err(),
        ControlError::NoFrame { step: 0, .. }
    ));
}

#[test]
fn a_rejected_command_is_counted_and_the_previous_one_stays() {
    let log = Rc::new(RefCell::new(Log::default()));
    let mut robot = FakeRobot::new(12, log.clone());
    robot.reject_every = Some(3);
    let mut c = build(
        camera(),
        drift(),
        robot,
        Zeros(3),
        ManualClock::new(),
        ControllerConfig::default(),
    );
    let r = c.run(9).unwrap();
    assert_eq!(r.faults.commands_rejected, 3);
    assert_eq!(log.borrow().commands.len(), 6);
    assert!(c.telemetry().records()[2].command_rejected);
}

#[test]
fn real_time_mode_waits_for_deadlines_and_counts_overruns() {
    let period = Duration::from_millis(150);
    let clock = ManualClock::new();
    let cfg = ControllerConfig {
        timing: Timing::RealTime { period },
        ..Default::default()
    };
    let log = Rc::new(RefCell::new(Log::default()));
    // Fast steps: the clock sits exactly on each deadline.
    let mut c = build(
        camera(),
        drift(),
        FakeRobot::new(12, log.clone()),
        Zeros(3),
        clock.clone(),
        cfg.clone(),
    );
    let r = c.run(10).unwrap();
    assert_eq!(r.faults.overruns, 0);
    assert_eq!(clock.now(), period * 10);
    // Each capture takes 200 ms: every step overruns.
    let slow = ManualClock::new();
    let cam = FakeCamera {
        clock: Some((slow.clone(), Duration::from_millis(200))),
        ..camera()
    };
    let mut c = build(cam, drift(), FakeRobot::new(12, log), Zeros(3), slow, cfg);
    let r = c.run(5).unwrap();
    assert_eq!(r.faults.overruns, 5);
    assert!(c.telemetry().records().iter().all(|s| s.overran));
}

#[test]
fn an_instruction_source_that_ends_early_stops_or_continues() {
    let tasks = sequencer::TaskSet::table_one();
    let script = || {
        ScriptedInstructions(sequencer::ScriptedSource::from_pattern(&tasks, "pattern4").unwrap())
    };
    let steps = script().0.len();
    let log = Rc::new(RefCell::new(Log::default()));
    let mut c = build(
        camera(),
        drift(),
        FakeRobot::new(12, log.clone()),
        script(),
        ManualClock::new(),
        ControllerConfig::default(),
    );
    let r = c.run(steps + 25).unwrap();
    assert!(r.ended_early && r.faults.source_ended);
    assert_eq!(r.steps, steps);
    let cfg = ControllerConfig {
        on_source_end: OnSourceEnd::ContinueWithZero,
        ..Default::default()
    };
    let mut c = build(
        camera(),
        drift(),
        FakeRobot::new(12, log),
        script(),
        ManualClock::new(),
        cfg,
    );
    let r = c.run(steps + 25).unwrap();
    assert!(!r.ended_early && r.faults.source_ended);
    assert_eq!(r.steps, steps + 25);
    assert!(c.telemetry().records().last().unwrap().input[24..27]
        .iter()
        .all(|&v| v == 0.0));
}

#[test]
fn nan_output_holds_the_last_safe_command_and_stops() {
    let log = Rc::new(RefCell::new(Log::default()));
    let policy = Drift {
        nan_at: Some(4),
        ..drift()
    };
    let mut c = build(
        camera(),
        policy,
        FakeRobot::new(12, log.clone()),
        Zeros(3),
        ManualClock::new(),
        ControllerConfig::default(),
    );
    let e = c.run(10).unwrap_err();
    assert!(
        matches!(
            e,
            ControlError::NonFinite {
                step: 3,
                channel: 3,
                ..
            }
        ),
        "{e}"
    );
    let log = log.borrow();
    // Three good commands, then the last one again (hold).
    assert_eq!(log.commands.len(), 4);
    assert_eq!(log.commands[3], log.commands[2]);
    assert_eq!(c.steps(), 3);
}

#[test]
fn safety_clamps_to_limits_and_caps_each_step() {
    struct Jump;
    impl Policy for Jump {
        fn width(&self) -> usize {
            27
        }
        fn reset(&mut self) -> Result<(), DeviceError> {
            Ok(())
        }
        fn step(&mut self, x: &[f32], _: &[f32]) -> Result<Vec<f32>, DeviceError> {
            let mut y = x.to_vec();
            y[0] = 10.0; // far outside RARM_JOINT0's limits
            y[12] = 3.0; // gripper beyond closed
            Ok(y)
        }
        fn snapshot(&self) -> Vec<f64> {
            Vec::new()
        }
        fn restore(&mut self, _: &[f64]) -> Result<(), DeviceError> {
            Ok(())
        }
        fn probes(&self) -> Vec<(String, Vec<f32>)> {
            Vec::new()
        }
    }
    let log = Rc::new(RefCell::new(Log::default()));
    let mut c = Controller::new(
        camera(),
        MeanEncoder(10),
        Jump,
        FakeRobot::new(12, log.clone()),
        Zeros(3),
        ManualClock::new(),
        Box::new(Identity),
        nextage_safety(0.05),
        ControllerConfig::default(),
    )
    .unwrap();
    let r = c.run(200).unwrap();
    let log = log.borrow();
    // Capped at 0.05 rad per step ...
    assert!((log.commands[0].joints[0] - 0.05).abs() < 1e-9);
    // ... and finally held at the joint limit.
    let limit = nextage::Nextage::bundled().unwrap().dual_arm_limits()[0].upper;
    assert!((log.commands.last().unwrap().joints[0] - limit).abs() < 1e-9);
    assert_eq!(log.commands[0].grippers[0], 1.0);
    assert!(r.faults.joints_clamped > 0 && r.faults.steps_capped > 0);
}

#[test]
fn parts_that_do_not_fit_are_a_setup_error() {
    let log = Rc::new(RefCell::new(Log::default()));
    let e = Controller::new(
        camera(),
        MeanEncoder(7),
        drift(),
        FakeRobot::new(12, log),
        Zeros(3),
        ManualClock::new(),
        Box::new(Identity),
        nextage_safety(0.05),
        ControllerConfig::default(),
    )
    .err()
    .unwrap();
    assert!(e.to_string().contains("7 features"), "{e}");
}

#[test]
fn telemetry_records_and_saves_every_step() {
    let log = Rc::new(RefCell::new(Log::default()));
    let mut c = build(
        camera(),
        drift(),
        FakeRobot::new(12, log),
        Zeros(3),
        ManualClock::new(),
        ControllerConfig::default(),
    );
    c.run(12).unwrap();
    let t = c.telemetry();
    assert_eq!(t.records().len(), 12);
    assert_eq!(t.probe("t").len(), 12);
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("telemetry.safetensors");
    t.save(&p, &serde_json::json!({"trial": 1})).unwrap();
    let bytes = std::fs::read(&p).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    assert_eq!(st.tensor("input").unwrap().shape(), &[12, 27]);
    assert_eq!(st.tensor("probe.t").unwrap().shape(), &[12, 1]);
    assert_eq!(st.tensor("timings").unwrap().shape(), &[12, 6]);
}

#[test]
fn the_mtrnn_policy_saves_and_restores_its_state() {
    let model = mtrnn::Mtrnn::<f32>::new(mtrnn::MtrnnConfig::default(), 3).unwrap();
    let mut p = MtrnnPolicy::new(model, mtrnn::InitialState::Mean).unwrap();
    let x = vec![0.4f32; 27];
    let r = vec![0.0f32; 27];
    for _ in 0..5 {
        p.step(&x, &r).unwrap();
    }
    let snap = p.snapshot();
    let a: Vec<Vec<f32>> = (0..5).map(|_| p.step(&x, &r).unwrap()).collect();
    p.restore(&snap).unwrap();
    let b: Vec<Vec<f32>> = (0..5).map(|_| p.step(&x, &r).unwrap()).collect();
    assert_eq!(a, b);
    let probes = p.probes();
    assert_eq!(probes[0].0, "Cf");
    assert_eq!(probes[0].1.len(), 80);
    assert_eq!(probes[1].1.len(), 20);
    p.reset().unwrap();
    assert_eq!(p.state().steps(), 0);
}

/// A frame filter that paints each frame with its own value and logs the
/// first joint of the state it was given.
struct Paint {
    value: u8,
    seen: Rc<RefCell<Vec<f64>>>,
}

impl FrameFilter for Paint {
    fn reset(&mut self) {
        self.value = 0;
    }
    fn filter(&mut self, frame: &mut Image, state: &RobotState) -> Result<(), DeviceError> {
        frame.data.iter_mut().for_each(|v| *v = self.value);
        self.seen.borrow_mut().push(state.joints[0]);
        Ok(())
    }
}

#[test]
fn a_frame_filter_sees_each_new_frame_with_the_state_read_beside_it() {
    let log = Rc::new(RefCell::new(Log::default()));
    let seen = Rc::new(RefCell::new(Vec::new()));
    let cam = FakeCamera {
        missing: vec![2],
        ..camera()
    };
    let mut ctl = build(
        cam,
        drift(),
        FakeRobot::new(12, log.clone()),
        Zeros(3),
        ManualClock::new(),
        ControllerConfig::default(),
    )
    // Taken as it is, not reset: the value set here is the one used.
    .with_frame_filter(Box::new(Paint {
        value: 51,
        seen: seen.clone(),
    }));
    for _ in 0..4 {
        ctl.step().unwrap();
        // The encoder saw the painted frame, never the camera's.
        assert!(ctl.features().iter().all(|&f| (f - 0.2).abs() < 1e-6));
    }
    // Not called for the missing frame at step 2 (the filtered frame of
    // step 1 is reused); each call got the state of its own step: the
    // joints the previous step commanded.
    let seen = seen.borrow();
    assert_eq!(seen.len(), 3);
    let commanded: Vec<f64> = log.borrow().commands.iter().map(|c| c.joints[0]).collect();
    assert_eq!(seen[0], 0.0);
    assert_eq!(seen[1], commanded[0]);
    assert_eq!(seen[2], commanded[2]);
}

/// A policy that echoes its input and records the mix of every step.
struct MixLog(usize, Rc<RefCell<Vec<Vec<f32>>>>);

impl Policy for MixLog {
    fn width(&self) -> usize {
        self.0
    }
    fn reset(&mut self) -> Result<(), DeviceError> {
        Ok(())
    }
    fn step(&mut self, x: &[f32], mix: &[f32]) -> Result<Vec<f32>, DeviceError> {
        self.1.borrow_mut().push(mix.to_vec());
        Ok(x.to_vec())
    }
    fn snapshot(&self) -> Vec<f64> {
        Vec::new()
    }
    fn restore(&mut self, _: &[f64]) -> Result<(), DeviceError> {
        Ok(())
    }
    fn probes(&self) -> Vec<(String, Vec<f32>)> {
        Vec::new()
    }
}

/// `Right` on steps 2 to 4, nothing on the others.
struct Phase;

impl InstructionSource for Phase {
    fn width(&self) -> usize {
        3
    }
    fn instruction(&mut self, t: usize) -> Result<Vec<f32>, SourceError> {
        Ok(if (2..5).contains(&t) {
            vec![1.0, 0.0, 0.0]
        } else {
            vec![0.0; 3]
        })
    }
}

#[test]
fn the_image_mix_while_instructed_applies_on_the_instructed_steps_only() {
    let run = |instructed: Option<f32>| {
        let mixes = Rc::new(RefCell::new(Vec::new()));
        let log = Rc::new(RefCell::new(Log::default()));
        let mut c = Controller::new(
            camera(),
            MeanEncoder(10),
            MixLog(27, mixes.clone()),
            FakeRobot::new(12, log),
            Phase,
            ManualClock::new(),
            Box::new(Identity),
            nextage_safety(0.05),
            ControllerConfig {
                mix_image: 0.5,
                mix_image_instructed: instructed,
                ..Default::default()
            },
        )
        .unwrap();
        c.run(7).unwrap();
        let image = RowLayout::nextage().image;
        let out: Vec<f32> = mixes.borrow().iter().map(|m| m[image.start]).collect();
        // The other channels keep their shares.
        for m in mixes.borrow().iter() {
            assert!(m[image.clone()].iter().all(|&v| v == m[image.start]));
            assert_eq!(m[0], 1.0, "the joints' share moved");
        }
        out
    };
    assert_eq!(run(None), [0.5; 7]);
    assert_eq!(run(Some(0.0)), [0.5, 0.5, 0.0, 0.0, 0.0, 0.5, 0.5]);
    let bad = Controller::new(
        camera(),
        MeanEncoder(10),
        MixLog(27, Rc::default()),
        FakeRobot::new(12, Rc::default()),
        Phase,
        ManualClock::new(),
        Box::new(Identity),
        nextage_safety(0.05),
        ControllerConfig {
            mix_image_instructed: Some(1.5),
            ..Default::default()
        },
    );
    let e = bad.err().expect("a share of 1.5 is refused").to_string();
    assert!(e.contains("image while instructed"), "{e}");
}

/// With a motor frame, the policy sees the measured joints moved into its
/// frame and its proposals are moved back before the safety filter: the
/// robot's tool points are the policy's shifted by the frame's shift.
#[test]
fn a_motor_frame_moves_what_the_policy_sees_and_what_the_robot_is_sent() {
    use nextage::nalgebra::Point3;
    use nextage::{Arm, IkOptions, IkTarget, NamedPose, Nextage};
    let robot = std::sync::Arc::new(Nextage::bundled().unwrap());
    let mut start = NamedPose::Initial.joints();
    for (arm, y) in [(Arm::Right, -0.12), (Arm::Left, 0.12)] {
        let t = IkTarget::pointing_down(Point3::new(0.30, y, -0.12));
        let r = robot
            .solve_ik(arm, &t, start.arm(arm), 0.0, &IkOptions::default())
            .unwrap();
        *start.arm_mut(arm) = r.q_array::<6>().unwrap();
    }
    let q0 = start.arms();
    let log = Rc::new(RefCell::new(Log::default()));
    let mut fake = FakeRobot::new(12, log.clone());
    fake.state.joints = q0.to_vec();
    let d = [0.02, 0.01];
    let mut c = build(
        camera(),
        drift(),
        fake,
        Zeros(3),
        ManualClock::new(),
        ControllerConfig::default(),
    )
    .with_motor_frame(Box::new(MovedFrame::shifted(robot.clone(), d)));
    c.run(1).unwrap();
    let seen: [f64; 12] = std::array::from_fn(|k| f64::from(c.telemetry().records()[0].input[k]));
    let sent: [f64; 12] = log.borrow().commands[0].joints.clone().try_into().unwrap();
    let (real, policy) = (
        robot.tool_points(&q0).unwrap(),
        robot.tool_points(&seen).unwrap(),
    );
    let proposed: [f64; 12] = std::array::from_fn(|k| seen[k] + 0.01);
    let (out, want) = (
        robot.tool_points(&sent).unwrap(),
        robot.tool_points(&proposed).unwrap(),
    );
    for k in 0..2 {
        let a = real[k] - policy[k];
        let b = out[k] - want[k];
        for (v, s) in [(a, "seen"), (b, "sent")] {
            assert!(
                (v.x - d[0]).abs() < 1e-4 && (v.y - d[1]).abs() < 1e-4 && v.z.abs() < 1e-4,
                "{s}: arm {k} moved by {v:?}"
            );
        }
    }
}
