//! The data stage: the demonstrator folds the shirt in the simulated cell
//! (`foldsim`), and the recordings are assembled by pattern into
//! `sequencer` datasets (joints, grippers and instructions per step, with
//! the head camera's frame).

use anyhow::{bail, Context, Result};
use controller::{ArmMask, ArmMaskConfig, FrameFilter, RobotState};
use foldsim::record::{mix_seed, record_sequence, SequenceRecord};
use foldsim::{DatasetPlan, Judge, RecordOptions, ShirtPosition, Subtask, SuccessCriteria, World};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sequencer::{
    ChannelLayout, Dataset, DatasetBuilder, Frames, ObjectPosition, Pattern, Recording, Role,
    SequenceMeta, TaskSet,
};
use serde_json::json;

use super::config::DataConfig;

/// A pattern's subtask names as foldsim subtasks.
///
/// # Errors
/// When a subtask name is not one foldsim can perform.
pub fn subtasks_of(pattern: &Pattern) -> Result<Vec<Subtask>> {
    pattern
        .subtask_names()
        .iter()
        .map(|n| {
            n.parse::<Subtask>()
                .with_context(|| format!("pattern '{}' cannot be simulated", pattern.name))
        })
        .collect()
}

/// One recorded sequence as sequencer recordings (one per subtask).
///
/// # Errors
/// When the record's arrays do not fit their shapes.
pub fn recordings(rec: &SequenceRecord) -> Result<Vec<Recording>> {
    let size = (rec.width as usize, rec.height as usize);
    rec.subtasks
        .iter()
        .map(|s| recording(size, s, s.frames.clone()))
        .collect()
}

/// [`recordings`], moving the frames out of `rec` instead of copying them.
fn into_recordings(mut rec: SequenceRecord) -> Result<Vec<Recording>> {
    let size = (rec.width as usize, rec.height as usize);
    rec.subtasks
        .iter_mut()
        .map(|s| {
            let frames = s.frames.take();
            recording(size, s, frames)
        })
        .collect()
}

/// One subtask of a `(width, height)` record as a recording, with
/// `frames` (its own).
fn recording(
    (w, h): (usize, usize),
    s: &foldsim::SubtaskRecord,
    frames: Option<Vec<u8>>,
) -> Result<Recording> {
    let n = s.steps();
    let f32s = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
    let mut r = Recording::new(s.subtask.name(), n)
        .with_group(ChannelLayout::JOINTS, 12, f32s(&s.joints))?
        .with_group(ChannelLayout::GRIPPERS, 2, f32s(&s.grippers))?;
    if let Some(px) = frames {
        r = r.with_frames(Frames::new(n, h, w, px)?)?;
    }
    Ok(r)
}

/// The recorded sequences of one role.
#[derive(Debug)]
pub struct RecordedSet {
    /// Training or test.
    pub role: Role,
    /// The sequences, pattern-major.
    pub records: Vec<SequenceRecord>,
}

/// What [`record_sets`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Judged {
    /// Demonstrated subtasks the judge passed.
    pub successful: usize,
    /// Demonstrated subtasks judged.
    pub total: usize,
}

/// Whether [`record_sets`] records the camera's frames, and how.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FrameRecording {
    /// No frames.
    Off,
    /// The frames as the camera gives them.
    AsSeen,
    /// The frames with the arms masked out ([`mask_record`]).
    ArmsMasked(ArmMaskConfig),
}

impl FrameRecording {
    /// [`FrameRecording::ArmsMasked`] with `mask`, else
    /// [`FrameRecording::AsSeen`].
    pub fn with_mask(mask: Option<ArmMaskConfig>) -> FrameRecording {
        mask.map_or(FrameRecording::AsSeen, FrameRecording::ArmsMasked)
    }
}

/// Records every pattern of each role at its positions: the training
/// patterns at `train_positions`, the test patterns at `test_positions`
/// (seeded apart), each subtask judged against the nominal demonstration.
/// `on_sequence` is called after each sequence (for progress).
///
/// # Errors
/// When a position is out of reach, a pattern cannot be simulated or its
/// phase lengths differ from the demonstrator's.
pub fn record_sets(
    world: &mut World,
    tasks: &TaskSet,
    train_positions: &[ShirtPosition],
    test_positions: &[ShirtPosition],
    seed: u64,
    frames: FrameRecording,
    mut on_sequence: impl FnMut(Role, &SequenceRecord),
) -> Result<(Vec<RecordedSet>, Judged)> {
    let mut sets: Vec<RecordedSet> = Vec::new();
    let judged = record_sets_into(
        world,
        tasks,
        train_positions,
        test_positions,
        seed,
        frames,
        |r| {
            on_sequence(r.role, &r.record);
            match sets.last_mut() {
                Some(set) if set.role == r.role => set.records.push(r.record),
                _ => sets.push(RecordedSet {
                    role: r.role,
                    records: vec![r.record],
                }),
            }
            Ok(())
        },
    )?;
    Ok((sets, judged))
}

/// One recorded sequence as [`record_sets_into`] hands it over.
#[derive(Debug)]
pub struct Recorded {
    /// Training or test.
    pub role: Role,
    /// Its place among its role's sequences (pattern-major).
    pub index: usize,
    /// How many sequences its role records.
    pub of: usize,
    /// The sequence.
    pub record: SequenceRecord,
}

/// [`record_sets`], handing each sequence to `consume` as soon as it and
/// every sequence before it are recorded and judged (the training role's
/// first), instead of keeping them all: at most a few sequences' frames are
/// held at once. An error of `consume` stops the recording and is
/// returned.
///
/// # Errors
/// As [`record_sets`], and `consume`'s.
pub fn record_sets_into(
    world: &mut World,
    tasks: &TaskSet,
    train_positions: &[ShirtPosition],
    test_positions: &[ShirtPosition],
    seed: u64,
    frames: FrameRecording,
    mut consume: impl FnMut(Recorded) -> Result<()>,
) -> Result<Judged> {
    let mask = match frames {
        FrameRecording::ArmsMasked(c) => Some(c),
        _ => None,
    };
    let frames = frames != FrameRecording::Off;
    for p in train_positions.iter().chain(test_positions) {
        world
            .demonstrator()
            .check_position(p)
            .with_context(|| format!("shirt position '{}'", p.label))?;
    }
    let mut judge = Judge::for_world(world, SuccessCriteria::default())?;
    let behaviour_steps = world.config().demo.behaviour_steps;
    let mut judged = Judged::default();
    for (role, positions, seed) in [
        (Role::Train, train_positions, seed),
        (Role::Test, test_positions, mix_seed(seed, 0x7e57)),
    ] {
        let patterns: Vec<(String, Vec<Subtask>)> = tasks
            .patterns_with_role(role)
            .map(|p| Ok((p.name.clone(), subtasks_of(p)?)))
            .collect::<Result<_>>()?;
        let plan = DatasetPlan::cross(&patterns, positions, seed);
        let mut jobs = Vec::with_capacity(plan.sequences.len());
        for spec in &plan.sequences {
            let schedule = tasks.schedule(&spec.name)?;
            let seg = &schedule.segments()[0];
            if seg.behaviour_steps != behaviour_steps {
                bail!(
                    "pattern '{}' has {}-step behaviour phases but the demonstrator makes {}",
                    spec.name,
                    seg.behaviour_steps,
                    behaviour_steps
                );
            }
            let options = RecordOptions {
                instruction_steps: seg.instruction_steps,
                frames,
            };
            jobs.push((spec, options));
        }
        let of = jobs.len();
        record_each(world, mask, &jobs, |index, rec| {
            for s in &rec.subtasks {
                let v = judge.subtask(s.subtask, &s.start, &s.end)?;
                judged.successful += v.success as usize;
                judged.total += 1;
                if !v.success {
                    eprintln!(
                        "warning: demonstration {} at {} subtask {}: {}",
                        rec.name,
                        rec.position.label,
                        s.subtask,
                        v.reason.unwrap_or_default()
                    );
                }
            }
            consume(Recorded {
                role,
                index,
                of,
                record: rec,
            })
        })?;
    }
    Ok(judged)
}

/// Records the sequences `jobs` (each with the arms masked out of its
/// frames when `mask` is given) side by side on the available cores, each
/// worker on its own copy of `world`, and hands each to `consume` with its
/// index, in order, as soon as it and those before it are done. Every
/// sequence starts from a reset of the world and its own seed, so the
/// records do not depend on the worker count. An error (a worker's or
/// `consume`'s) stops the workers before their next sequence.
fn record_each(
    world: &World,
    mask: Option<ArmMaskConfig>,
    jobs: &[(&foldsim::SequenceSpec, RecordOptions)],
    mut consume: impl FnMut(usize, SequenceRecord) -> Result<()>,
) -> Result<()> {
    use std::sync::atomic::{AtomicBool, Ordering};
    let workers = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(jobs.len())
        .max(1);
    let stop = AtomicBool::new(false);
    let run = |w: usize, tx: &std::sync::mpsc::Sender<(usize, Result<SequenceRecord>)>| {
        let send = |i, r| tx.send((i, r)).is_ok();
        let mut world = world.clone();
        let mut mask = match mask {
            Some(c) => match controller::sim::arm_mask(&world, c) {
                Ok(m) => Some(m),
                Err(e) => {
                    send(w, Err(anyhow::anyhow!("the arm mask: {e}")));
                    return;
                }
            },
            None => None,
        };
        for (i, (spec, options)) in jobs.iter().enumerate().skip(w).step_by(workers) {
            if stop.load(Ordering::Relaxed) {
                return;
            }
            let rec = record_one(&mut world, mask.as_mut(), spec, options);
            let failed = rec.is_err();
            if !send(i, rec) || failed {
                return;
            }
        }
    };
    let (tx, rx) = std::sync::mpsc::channel::<(usize, Result<SequenceRecord>)>();
    std::thread::scope(|scope| -> Result<()> {
        let handles: Vec<_> = (0..workers)
            .map(|w| {
                let tx = tx.clone();
                let run = &run;
                scope.spawn(move || run(w, &tx))
            })
            .collect();
        drop(tx);
        let mut pending = std::collections::BTreeMap::new();
        let mut next = 0;
        let result = (|| -> Result<()> {
            for (i, rec) in rx.iter() {
                pending.insert(i, rec?);
                while let Some(rec) = pending.remove(&next) {
                    consume(next, rec)?;
                    next += 1;
                }
            }
            if next < jobs.len() {
                bail!("a recording worker stopped before sequence {next}");
            }
            Ok(())
        })();
        stop.store(true, Ordering::Relaxed);
        drop(rx);
        let panicked = handles.into_iter().any(|h| h.join().is_err());
        match result {
            Err(e) => Err(e),
            Ok(()) if panicked => bail!("a recording worker panicked"),
            Ok(()) => Ok(()),
        }
    })
}

/// Records one sequence; with `mask`, the arms are masked out of its
/// frames, from the scene without the arms at its start when the mask
/// starts from a background.
fn record_one(
    world: &mut World,
    mask: Option<&mut ArmMask>,
    spec: &foldsim::SequenceSpec,
    options: &RecordOptions,
) -> Result<SequenceRecord> {
    let background = match &mask {
        Some(m) if m.config().background => {
            world.reset(&spec.position)?;
            let c = world.config().camera;
            let mut b = vec![0u8; c.frame_len()];
            world.render_without_arms_into(&mut b)?;
            Some(b)
        }
        _ => None,
    };
    let mut rec = record_sequence(
        world,
        &spec.name,
        &spec.subtasks,
        &spec.position,
        spec.seed,
        options,
    )?;
    if let Some(m) = mask {
        mask_record(m, &mut rec, background.as_deref())?;
    }
    Ok(rec)
}

/// Masks the arms out of a recorded sequence's frames, step by step from
/// its first frame (the memory runs on across its subtasks, as the
/// controller's does across a trial), with each step's recorded joints and
/// grippers: the state the frame shows. `background`, when given, is the
/// scene without the arms at the start ([`ArmMask::start_from`]).
///
/// # Errors
/// When a frame or a state does not fit the mask.
pub fn mask_record(
    mask: &mut ArmMask,
    rec: &mut SequenceRecord,
    background: Option<&[u8]>,
) -> Result<()> {
    mask.reset();
    if let Some(b) = background {
        mask.start_from(b).map_err(|e| anyhow::anyhow!(e.0))?;
    }
    let len = rec.width as usize * rec.height as usize * 3;
    for s in &mut rec.subtasks {
        let Some(frames) = &mut s.frames else {
            continue;
        };
        for (t, frame) in frames.chunks_exact_mut(len).enumerate() {
            let state = RobotState {
                joints: s.joints[t * 12..(t + 1) * 12].to_vec(),
                grippers: s.grippers[t * 2..(t + 1) * 2].to_vec(),
            };
            mask.apply(frame, &state)
                .map_err(|e| anyhow::anyhow!("masking {} step {t}: {e}", s.subtask))?;
        }
    }
    Ok(())
}

/// Assembles one role's records into a dataset with the 17-channel layout
/// (joints, grippers, instruction; the image features are added once the
/// CAE is trained) and the frames, copying the frames (the experiment's
/// stages assemble theirs as they are recorded, moving them).
///
/// # Errors
/// When the records do not fit the task set's schedules.
pub fn build_dataset(
    set: &RecordedSet,
    tasks: &TaskSet,
    world: &foldsim::WorldConfig,
    generator: &str,
) -> Result<Dataset> {
    let frames = set
        .records
        .iter()
        .flat_map(|r| &r.subtasks)
        .map(frame_bytes)
        .sum();
    let mut builder = dataset_builder(frames, world, generator)?;
    for rec in &set.records {
        builder.push(meta_of(rec, set.role, tasks)?, &recordings(rec)?)?;
    }
    Ok(builder.build()?)
}

/// Datasets assembled from [`record_sets_into`]'s sequences as they come,
/// one per role, each sequence's frames moved in and its record dropped.
struct Assembly<'a> {
    tasks: &'a TaskSet,
    world: &'a foldsim::WorldConfig,
    generator: &'a str,
    builders: Vec<(Role, DatasetBuilder)>,
}

impl<'a> Assembly<'a> {
    fn new(tasks: &'a TaskSet, world: &'a foldsim::WorldConfig, generator: &'a str) -> Self {
        Assembly {
            tasks,
            world,
            generator,
            builders: Vec::new(),
        }
    }

    /// Adds `r` to its role's dataset (a new one, with room for the frames
    /// of as many sequences as its role records, at its first sequence).
    fn push(&mut self, r: Recorded) -> Result<()> {
        if r.index == 0 {
            let frames: usize = r.record.subtasks.iter().map(frame_bytes).sum();
            let builder = dataset_builder(frames * r.of, self.world, self.generator)?;
            self.builders.push((r.role, builder));
        }
        let Some((_, builder)) = self.builders.last_mut().filter(|(role, _)| *role == r.role)
        else {
            bail!(
                "sequence {} of the {:?} set came before its first",
                r.index,
                r.role
            );
        };
        let meta = meta_of(&r.record, r.role, self.tasks)?;
        builder.push(meta, &into_recordings(r.record)?)?;
        Ok(())
    }

    /// The datasets, by role in recording order.
    fn finish(self) -> Result<Vec<(Role, Dataset)>> {
        self.builders
            .into_iter()
            .map(|(role, b)| Ok((role, b.build()?)))
            .collect()
    }
}

/// Bytes of a subtask's frames (0 without frames).
fn frame_bytes(s: &foldsim::SubtaskRecord) -> usize {
    s.frames.as_ref().map_or(0, |f| f.len())
}

/// A builder with the dataset's attributes and room for `frame_bytes` of
/// frames.
fn dataset_builder(
    frame_bytes: usize,
    world: &foldsim::WorldConfig,
    generator: &str,
) -> Result<DatasetBuilder> {
    let layout = ChannelLayout::nextage().without(&[ChannelLayout::IMAGE])?;
    let mut builder = DatasetBuilder::new(layout);
    // The frames, copied once (growing a buffer of hundreds of MB by
    // doubling copies it again and faults in fresh pages each time).
    builder.reserve_frames(frame_bytes);
    builder
        .attribute("generator", json!(generator))
        .attribute("world_config", serde_json::to_value(world)?)
        .attribute(
            "image_size",
            json!([world.camera.height, world.camera.width]),
        );
    Ok(builder)
}

/// The sequence's metadata: its pattern's schedule, role, shirt position
/// and seed.
fn meta_of(rec: &SequenceRecord, role: Role, tasks: &TaskSet) -> Result<SequenceMeta> {
    Ok(SequenceMeta::new(tasks.schedule(&rec.name)?)
        .with_role(role)
        .with_position(ObjectPosition {
            label: rec.position.label.clone(),
            x: rec.position.x,
            y: rec.position.y,
            yaw: rec.position.yaw,
        })
        .with_seed(rec.seed))
}

/// The training and test datasets of the experiment.
#[derive(Debug)]
pub struct Datasets {
    /// Patterns 1-3 at the training positions.
    pub train: Dataset,
    /// Pattern 4 at the test positions (the references of the test trials).
    pub test: Dataset,
    /// The demonstrations' own verdicts.
    pub judged: Judged,
}

/// Records both datasets for `config`.
///
/// # Errors
/// As [`record_sets`] and [`build_dataset`].
pub fn generate(
    config: &DataConfig,
    tasks: &TaskSet,
    on_sequence: impl FnMut(Role, &SequenceRecord),
) -> Result<Datasets> {
    config.world.validate()?;
    let first = config
        .train_positions
        .first()
        .context("no training positions")?;
    if config.test_positions.is_empty() {
        bail!("no test positions");
    }
    let mut world = World::new(config.world.clone(), first)
        .with_context(|| format!("training position '{}'", first.label))?;
    let (sets, judged) = record_datasets(
        &mut world,
        tasks,
        (&config.train_positions, &config.test_positions),
        config.seed,
        config,
        "foldsim (motion_switching::experiment)",
        on_sequence,
    )?;
    let mut sets = sets.into_iter();
    let (Some((Role::Train, train)), Some((Role::Test, test))) = (sets.next(), sets.next()) else {
        bail!("the recording gave no training or no test set");
    };
    Ok(Datasets {
        train,
        test,
        judged,
    })
}

/// `count` shirt positions drawn uniformly (seeded) from the rectangle
/// that `around` spans in x and y, with yaw 0, labelled `c1`, `c2`, ...
///
/// # Errors
/// When `around` is empty or holds a non-finite coordinate.
pub fn scattered_positions(
    count: usize,
    around: &[ShirtPosition],
    seed: u64,
) -> Result<Vec<ShirtPosition>> {
    if around.is_empty() {
        bail!("no positions to scatter around");
    }
    if let Some(p) = around
        .iter()
        .find(|p| !(p.x.is_finite() && p.y.is_finite()))
    {
        bail!("shirt position '{}' has a non-finite coordinate", p.label);
    }
    let (x, y) = span(around);
    Ok(scatter(count, x, y, seed)
        .into_iter()
        .enumerate()
        .map(|(i, [px, py])| ShirtPosition::new(format!("c{}", i + 1), px, py))
        .collect())
}

/// The ranges `(x, y)` (m, low to high) that `positions` span; `(0, 0)`
/// each when there are none.
pub fn span(positions: &[ShirtPosition]) -> ([f64; 2], [f64; 2]) {
    let Some(first) = positions.first() else {
        return ([0.0; 2], [0.0; 2]);
    };
    let (mut x, mut y) = ([first.x; 2], [first.y; 2]);
    for p in positions {
        x = [x[0].min(p.x), x[1].max(p.x)];
        y = [y[0].min(p.y), y[1].max(p.y)];
    }
    (x, y)
}

/// `count` points `[x, y]` drawn uniformly (seeded) from the rectangle
/// `x` by `y` (each low to high, finite).
pub fn scatter(count: usize, x: [f64; 2], y: [f64; 2], seed: u64) -> Vec<[f64; 2]> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..count)
        .map(|_| {
            let px = rng.random_range(x[0]..=x[1]);
            let py = rng.random_range(y[0]..=y[1]);
            [px, py]
        })
        .collect()
}

/// The CAE's extra demonstrations: every training pattern at `count`
/// [`scattered_positions`] around `config`'s training positions, frames
/// included, seeded apart from the training and test demonstrations. With
/// the judge's verdicts (a failed demonstration's frames are still
/// plausible camera frames, so it is kept).
///
/// # Errors
/// When `count` is 0, and as [`record_sets`] and [`build_dataset`].
pub fn cae_demonstrations(
    config: &DataConfig,
    count: usize,
    tasks: &TaskSet,
    on_sequence: impl FnMut(Role, &SequenceRecord),
) -> Result<(Dataset, Judged)> {
    if count == 0 {
        bail!("no extra positions to demonstrate");
    }
    let seed = mix_seed(config.seed, 0xcae);
    let positions = scattered_positions(count, &config.train_positions, seed)?;
    let mut world = World::new(config.world.clone(), &positions[0])
        .with_context(|| format!("extra position '{}'", positions[0].label))?;
    let (sets, judged) = record_datasets(
        &mut world,
        tasks,
        (&positions, &[]),
        seed,
        config,
        "foldsim (motion_switching::experiment, CAE-only frames)",
        on_sequence,
    )?;
    let (_, ds) = sets
        .into_iter()
        .next()
        .context("the recording gave no set")?;
    Ok((ds, judged))
}

/// The patterns of each role at its positions (`(train, test)`; frames as
/// `config` records them) as one dataset per role with sequences, in
/// recording order, each assembled as it is recorded.
fn record_datasets(
    world: &mut World,
    tasks: &TaskSet,
    (train, test): (&[ShirtPosition], &[ShirtPosition]),
    seed: u64,
    config: &DataConfig,
    generator: &str,
    mut on_sequence: impl FnMut(Role, &SequenceRecord),
) -> Result<(Vec<(Role, Dataset)>, Judged)> {
    let mut assembly = Assembly::new(tasks, &config.world, generator);
    let judged = record_sets_into(
        world,
        tasks,
        train,
        test,
        seed,
        FrameRecording::with_mask(config.arm_mask),
        |r| {
            on_sequence(r.role, &r.record);
            assembly.push(r)
        },
    )?;
    Ok((assembly.finish()?, judged))
}

/// Every `k`-th frame of the held-out demonstrations validates the CAE
/// (8: as many frames as every 4th of the test sequences gave before, at
/// the default layout).
pub const VAL_STRIDE: usize = 8;

/// Held-out frames for the CAE's validation (early stopping and the best
/// epoch kept): every training pattern at every training position once
/// more, seeded apart from the training, test and CAE-only demonstrations,
/// so the demonstrator's jitter differs; of their frames, every
/// [`VAL_STRIDE`]-th (counted over the sequences in order), kept as they
/// are recorded. Nothing of the test pattern or the test positions is in
/// them: no choice in training is made on the test set. With the number of
/// sequences.
///
/// # Errors
/// As [`record_sets`], or when the recording gave no frames.
pub fn cae_validation_demonstrations(
    config: &DataConfig,
    tasks: &TaskSet,
    mut on_sequence: impl FnMut(Role, &SequenceRecord),
) -> Result<(Frames, usize)> {
    let seed = mix_seed(config.seed, 0x7a11d);
    let positions = &config.train_positions;
    let first = positions.first().context("no training positions")?;
    let mut world = World::new(config.world.clone(), first)
        .with_context(|| format!("training position '{}'", first.label))?;
    let (w, h) = (config.world.camera.width, config.world.camera.height);
    let frame = config.world.camera.frame_len();
    let (mut kept, mut seen, mut sequences) = (Vec::new(), 0usize, 0usize);
    record_sets_into(
        &mut world,
        tasks,
        positions,
        &[],
        seed,
        FrameRecording::with_mask(config.arm_mask),
        |r| {
            on_sequence(r.role, &r.record);
            sequences += 1;
            if r.index == 0 {
                let steps: usize = r.record.subtasks.iter().map(|s| s.steps()).sum();
                kept.reserve_exact((steps * r.of).div_ceil(VAL_STRIDE) * frame);
            }
            for s in &r.record.subtasks {
                let px = s
                    .frames
                    .as_deref()
                    .context("a held-out demonstration without frames")?;
                for f in px.chunks_exact(frame) {
                    if seen.is_multiple_of(VAL_STRIDE) {
                        kept.extend_from_slice(f);
                    }
                    seen += 1;
                }
            }
            Ok(())
        },
    )?;
    let n = kept.len() / frame.max(1);
    Ok((Frames::new(n, h as usize, w as usize, kept)?, sequences))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sequences_stream_in_order_and_a_consumer_error_stops_the_recording() {
        let c = crate::experiment::ExperimentConfig::quick().data;
        let tasks = TaskSet::table_one();
        let world = || World::new(c.world.clone(), &c.train_positions[0]).unwrap();
        let record = |consume: &mut dyn FnMut(Recorded) -> Result<()>| {
            record_sets_into(
                &mut world(),
                &tasks,
                &c.train_positions,
                &c.test_positions,
                c.seed,
                FrameRecording::AsSeen,
                consume,
            )
        };
        let mut seen = Vec::new();
        let judged = record(&mut |r| {
            seen.push((
                r.role,
                r.index,
                r.of,
                r.record.seed,
                r.record.subtasks[0].frames.clone(),
            ));
            Ok(())
        })
        .unwrap();
        let (sets, judged2) = record_sets(
            &mut world(),
            &tasks,
            &c.train_positions,
            &c.test_positions,
            c.seed,
            FrameRecording::AsSeen,
            |_, _| {},
        )
        .unwrap();
        assert_eq!(judged, judged2);
        let collected: Vec<_> = sets
            .iter()
            .flat_map(|s| {
                let of = s.records.len();
                s.records
                    .iter()
                    .enumerate()
                    .map(move |(i, r)| (s.role, i, of, r.seed, r.subtasks[0].frames.clone()))
            })
            .collect();
        assert_eq!(seen, collected, "the same sequences, in the same order");
        assert!(seen.len() >= 4 && seen[0].4.is_some());
        let mut calls = 0;
        let err = record(&mut |r| {
            calls += 1;
            if r.index == 1 {
                bail!("no room for sequence {}", r.index);
            }
            Ok(())
        })
        .unwrap_err();
        assert!(err.to_string().contains("no room for sequence 1"), "{err}");
        assert_eq!(calls, 2, "nothing after the failing sequence");
    }

    #[test]
    fn scattered_positions_fill_the_rectangle_reproducibly() {
        let around = [
            ShirtPosition::new("a", 0.27, -0.01),
            ShirtPosition::new("b", 0.33, 0.01),
            ShirtPosition::new("c", 0.30, 0.0),
        ];
        let p = scattered_positions(200, &around, 5).unwrap();
        assert_eq!(p.len(), 200);
        assert_eq!(p[0].label, "c1");
        assert!(p.iter().all(|q| (0.27..=0.33).contains(&q.x)
            && (-0.01..=0.01).contains(&q.y)
            && q.yaw == 0.0));
        // Spread over the whole rectangle, not clustered in a corner.
        let xs: Vec<f64> = p.iter().map(|q| q.x).collect();
        assert!(xs.iter().any(|&x| x < 0.285) && xs.iter().any(|&x| x > 0.315));
        assert_eq!(scattered_positions(200, &around, 5).unwrap(), p);
        assert_ne!(scattered_positions(200, &around, 6).unwrap(), p);
        // One position spans a point.
        let one = scattered_positions(3, &around[..1], 1).unwrap();
        assert!(one.iter().all(|q| q.x == 0.27 && q.y == -0.01));
    }

    #[test]
    fn scattered_positions_reject_bad_input() {
        assert!(scattered_positions(3, &[], 1).is_err());
        let e = scattered_positions(3, &[ShirtPosition::new("n", f64::NAN, 0.0)], 1)
            .unwrap_err()
            .to_string();
        assert!(e.contains("'n'"), "{e}");
    }
}
