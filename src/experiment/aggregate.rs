//! The MTRNN stage's second round, [`MtrnnStage::aggregate`]: the trained
//! ensemble's own camera features in the data, relabelled by the
//! demonstrator, in the spirit of DAgger (Ross, Gordon and Bagnell 2011).
//!
//! In closed loop the network sees the cloth as its own folds leave it,
//! which no demonstration shows; `docs/experiment.md` (*The policy's own
//! frames in the data*) measures what that does to the last fold. Here the
//! first round's ensemble runs every training sequence (its pattern at its
//! shirt position, or shifted a few millimetres from it,
//! [`AggregateConfig::shift`]), and each rollout becomes a training sequence whose
//! image channels are what the camera gave the network at each step and
//! whose joints and grippers are the demonstrator's ([`Relabel`]): the
//! nominal demonstration from the same start, what the rollout should have
//! done step for step, or each subtask planned from the cloth as the
//! rollout left it. The image channels are inputs, and targets only as
//! much as [`AggregateConfig::image_loss`] says. Only training patterns at
//! training positions are rolled out.
//!
//! [`MtrnnStage::aggregate`]: super::MtrnnStage::aggregate

use anyhow::{ensure, Context, Result};
use foldsim::record::record_subtask;
use foldsim::{RecordOptions, ShirtPosition, World, WorldConfig};
use mtrnn::Sequence;
use sequencer::{ChannelLayout, Dataset, Normaliser, TaskSet};
use serde::{Deserialize, Serialize};

use std::time::Instant;

use mtrnn::Mtrnn;

use super::rundir::RunDir;
use super::trial::{self, Models, Motion, TrialRun, TrialSpec};
use super::{data, models, AggregateConfig, Experiment, MemberData, MtrnnStage, Relabel};

/// The salt of the rollouts' shifts ([`super::shirt_shift`]).
const ROLLOUT_SALT: u64 = 0x5a1f_7ed0;

/// One trial per training sequence: its pattern at its shirt position, no
/// slip, no recovery. With `shift = Some((bound, seed))` the shirt of
/// sequence `n` is moved by up to `bound` (m) in x and in y, uniformly,
/// drawn from `seed` and `n` alone ([`AggregateConfig::shift`]); with
/// `None` it lies exactly there.
///
/// # Errors
/// When a sequence has no shirt position or its pattern is not one the
/// cell can simulate.
pub fn rollout_specs(
    train: &Dataset,
    tasks: &TaskSet,
    shift: Option<(f64, u64)>,
) -> Result<Vec<TrialSpec>> {
    (0..train.len())
        .map(|n| {
            let meta = train.sequence_meta(n)?;
            let name = meta.schedule.pattern();
            let p = meta
                .object_position
                .as_ref()
                .with_context(|| format!("training sequence {n} ({name}) has no shirt position"))?;
            let [dx, dy] = shift.map_or([0.0; 2], |(bound, seed)| {
                super::shirt_shift(bound, seed, ROLLOUT_SALT, n)
            });
            Ok(TrialSpec {
                label: format!("rollout {name} at {}", p.label),
                pattern: name.to_string(),
                subtasks: data::subtasks_of(tasks.pattern(name)?)?,
                position: ShirtPosition {
                    label: p.label.clone(),
                    x: p.x + dx,
                    y: p.y + dy,
                    yaw: p.yaw,
                },
                slip: None,
                recover: false,
                keep_frames: false,
            })
        })
        .collect()
}

/// The demonstrator's motion that `run` (a rollout of `run.spec`'s
/// subtasks, one attempt each) is relabelled with, as `relabel` says:
/// the nominal demonstration from the rollout's start, or every subtask
/// planned from the cloth as the rollout left it before that subtask
/// ([`TrialRun::cloth`]). `None` when the demonstrator cannot plan one of
/// them from there (a fold gone so far astray that the subtask's grasp is
/// out of reach, or its landmarks coincide).
///
/// # Errors
/// When the nominal demonstration cannot be planned, or `run` is not a
/// one-attempt-per-subtask rollout.
pub fn relabel_motion(
    run: &TrialRun,
    world: &WorldConfig,
    instruction_steps: usize,
    relabel: Relabel,
) -> Result<Option<Motion>> {
    let spec = &run.spec;
    if relabel == Relabel::Nominal {
        let motion = trial::nominal_rows(world, &spec.position, &spec.subtasks, instruction_steps)?;
        return Ok(Some(motion));
    }
    let planned: Vec<_> = run.attempts.iter().map(|a| a.subtask).collect();
    ensure!(
        planned == spec.subtasks && run.cloth.len() == planned.len() + 1,
        "{}: {} attempts and {} cloth states for {} subtasks: not a rollout of one attempt each",
        spec.label,
        planned.len(),
        run.cloth.len(),
        spec.subtasks.len()
    );
    let mut w = World::new(world.clone(), &spec.position)?;
    let options = RecordOptions {
        instruction_steps,
        frames: false,
    };
    let mut motion = Motion::default();
    for (&s, start) in planned.iter().zip(&run.cloth) {
        w.reset_to(start)?;
        match record_subtask(&mut w, s, None, &options) {
            Ok(r) => trial::append_motion(&mut motion, &r),
            Err(foldsim::Error::OutOfReach { .. } | foldsim::Error::InvalidConfig { .. }) => {
                return Ok(None)
            }
            Err(e) => return Err(e.into()),
        }
    }
    Ok(Some(motion))
}

/// The relabelled copy of `recorded` (a normalised training sequence) from
/// `run`, the rollout of its pattern at its position: every row's joints
/// and grippers `motion`'s ([`relabel_motion`]), its image channels the
/// features the camera gave the network at that step (the controller's
/// input row `t` stands beside the recorded row `t`: both are the state
/// after the command before), the instructions as recorded.
///
/// # Errors
/// When the rollout, the motion and the sequence differ in length, or the
/// normaliser does not fit them.
pub fn relabelled(
    recorded: &Sequence<f32>,
    run: &TrialRun,
    motion: &Motion,
    normaliser: &Normaliser,
) -> Result<Sequence<f32>> {
    let (joints, grippers) = motion;
    let n = recorded.len();
    ensure!(
        n > 0 && joints.len() == n && grippers.len() == n && run.features.len() == n,
        "{}: the rollout has {} steps and the demonstration {}, the recorded sequence {n}",
        run.spec.label,
        run.features.len(),
        joints.len()
    );
    let layout = normaliser.layout();
    let (jr, gr, ir) = (
        layout.range(ChannelLayout::JOINTS)?,
        layout.range(ChannelLayout::GRIPPERS)?,
        layout.range(ChannelLayout::IMAGE)?,
    );
    ensure!(
        jr.len() == joints[0].len() && gr.len() == 2,
        "the normaliser has {} joint and {} gripper channels, the demonstration {} and 2",
        jr.len(),
        gr.len(),
        joints[0].len()
    );
    let mut rows = Vec::with_capacity(n);
    for t in 0..n {
        let mut row = recorded.row(t).to_vec();
        normaliser.denormalise_row(t, &mut row)?;
        for (d, v) in row[jr.clone()].iter_mut().zip(&joints[t]) {
            *d = *v as f32;
        }
        for (d, v) in row[gr.clone()].iter_mut().zip(&grippers[t]) {
            *d = *v as f32;
        }
        normaliser.normalise_row(t, &mut row)?;
        let seen = &run.features[t];
        ensure!(
            seen.len() == ir.len(),
            "{} step {t}: {} image features, the layout has {}",
            run.spec.label,
            seen.len(),
            ir.len()
        );
        row[ir.clone()].copy_from_slice(seen);
        rows.push(row);
    }
    Ok(Sequence::from_rows(&rows)?)
}

/// The loss weight of every channel of a relabelled rollout: `image_loss`
/// on the image channels, 1 elsewhere; `None` for an `image_loss` of 1
/// (no weights, every channel a target as in the recorded sequences).
///
/// # Errors
/// When the normaliser's layout has no image channels.
pub fn image_weights(normaliser: &Normaliser, image_loss: f64) -> Result<Option<Vec<f32>>> {
    if image_loss == 1.0 {
        return Ok(None);
    }
    let layout = normaliser.layout();
    let image = layout.range(ChannelLayout::IMAGE)?;
    Ok(Some(
        (0..layout.width())
            .map(|k| {
                if image.contains(&k) {
                    image_loss as f32
                } else {
                    1.0
                }
            })
            .collect(),
    ))
}

/// What the rollouts did, as `aggregate.json` records it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Rollout {
    /// The trial's label (`rollout PATTERN at POSITION`).
    pub label: String,
    /// Whether the first round's ensemble folded it.
    pub success: bool,
    /// Why not, when it did not.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    /// Its tool-point error against the nominal demonstration (cm).
    pub tip_error_cm: f64,
}

impl Rollout {
    /// The record of `run`.
    pub fn of(run: &TrialRun) -> Rollout {
        Rollout {
            label: run.spec.label.clone(),
            success: run.success,
            reason: run.reason.clone(),
            tip_error_cm: run.tip_error_cm,
        }
    }
}

/// What the second round did, in `mtrnn_outcome.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AggregateOutcome {
    /// Rollouts run (one per training sequence).
    pub rollouts: usize,
    /// Rollouts the first round's ensemble folded.
    pub rollout_successes: usize,
    /// Sequences of the second round (recorded, relabelled and their
    /// suffixes).
    pub sequences: usize,
    /// Rollouts the demonstrator could not plan a subtask of from the
    /// cloth they left ([`Relabel::Actual`]): their recorded sequence
    /// stands in the round in place of the relabelled one.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub unplanned: usize,
    /// Epochs of the second round.
    pub epochs: usize,
    /// Final training loss of the second round (the members' mean).
    pub final_loss: Option<f64>,
    /// Each member's.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub member_final_losses: Vec<Option<f64>>,
    /// Wall time of the rollouts and the second round (s).
    pub seconds: f64,
}

/// Whether `n` is 0 (then `mtrnn_outcome.json` leaves it out).
fn is_zero(n: &usize) -> bool {
    *n == 0
}

/// The second round's loss log of member `k` (member 0:
/// `mtrnn_aggregate_loss.csv`, then `mtrnn_m1_aggregate_loss.csv`, ...).
pub fn member_log(k: usize) -> String {
    if k == 0 {
        "mtrnn_aggregate_loss.csv".into()
    } else {
        format!("mtrnn_m{k}_aggregate_loss.csv")
    }
}

/// The rollouts' record in the run directory.
pub const ROLLOUTS_FILE: &str = "aggregate.json";

/// The inputs of the second round.
pub(super) struct RoundInputs<'a> {
    /// The run directory.
    pub rd: &'a RunDir,
    /// The training set, with its image features.
    pub train: &'a Dataset,
    /// The MTRNN's normaliser.
    pub normaliser: &'a Normaliser,
    /// The CAE, for the rollouts' frames.
    pub cae: &'a cae::Cae,
    /// Where each member's weights go.
    pub weights: &'a [String],
}

impl Experiment {
    /// The second round: rolls the first round's members out on the
    /// training sequences, relabels the rollouts, and trains each member on
    /// from its weights on the recorded and relabelled sequences (saving it
    /// over its first-round file, logging to [`member_log`]), writing
    /// [`ROLLOUTS_FILE`].
    ///
    /// # Errors
    /// When a rollout, the relabelling or training fails, or a file cannot
    /// be written.
    pub(super) fn aggregate_round(
        &self,
        i: &RoundInputs<'_>,
        round0: Vec<Mtrnn<f32>>,
    ) -> Result<(Vec<Mtrnn<f32>>, AggregateOutcome)> {
        let m = &self.config.mtrnn;
        let a = m.aggregate.as_ref().context("mtrnn.aggregate is not set")?;
        let started = Instant::now();
        let runs = self.rollouts(i, &round0, a)?;
        let rollouts: Vec<Rollout> = runs.iter().map(Rollout::of).collect();
        let successes = rollouts.iter().filter(|r| r.success).count();
        println!(
            "mtrnn: aggregate: the first round folds {successes} of its {} training sequences in closed loop",
            runs.len()
        );
        i.rd.write(
            ROLLOUTS_FILE,
            serde_json::to_string_pretty(&rollouts)?.as_bytes(),
        )?;
        let ((seqs, channel_weights), unplanned) = self.round_sequences(i, &runs, a)?;
        drop(runs);
        if unplanned > 0 {
            println!(
                "mtrnn: aggregate: {unplanned} rollouts left a cloth the demonstrator cannot plan from: their recorded sequences stand in for them"
            );
        }
        let (trained, reports) = self.train_round(i, round0, &seqs, channel_weights)?;
        let outcomes: Vec<models::MtrnnOutcome> =
            reports.iter().map(models::mtrnn_outcome).collect();
        let of = models::MtrnnOutcome::of_members(&outcomes, 0.0);
        let outcome = AggregateOutcome {
            rollouts: rollouts.len(),
            rollout_successes: successes,
            sequences: seqs.len(),
            unplanned,
            epochs: of.epochs,
            final_loss: of.final_loss,
            member_final_losses: of.member_final_losses,
            seconds: started.elapsed().as_secs_f64(),
        };
        println!(
            "mtrnn: aggregate: {} epochs on {} sequences in {:.1} s, final loss {}",
            outcome.epochs,
            outcome.sequences,
            outcome.seconds,
            outcome
                .final_loss
                .map_or_else(|| "-".to_string(), |l| format!("{l:.2e}"))
        );
        Ok((trained, outcome))
    }

    /// The first round's ensemble on every training sequence, in closed
    /// loop as [`AggregateConfig`] says.
    fn rollouts(
        &self,
        i: &RoundInputs<'_>,
        round0: &[Mtrnn<f32>],
        a: &AggregateConfig,
    ) -> Result<Vec<TrialRun>> {
        let (first, others) = round0.split_first().context("no MTRNN to roll out")?;
        let models = Models {
            cae: i.cae,
            mtrnn: first,
            members: others,
            normaliser: i.normaliser,
            monitor: None,
        };
        let runner = self.runner_of(models, 1.0, a.mix_image, a.max_joint_step)?;
        let shift = (a.shift > 0.0).then_some((a.shift, self.config.mtrnn.seed));
        let specs: Vec<(usize, TrialSpec)> = rollout_specs(i.train, &self.tasks, shift)?
            .into_iter()
            .map(|s| (1, s))
            .collect();
        self.run_specs(&runner, &specs, "rollouts")
    }

    /// The second round's sequences: the first round's (recorded, with
    /// their suffixes) and the rollouts relabelled as `relabel` says, with
    /// theirs (a rollout the demonstrator cannot plan from, its recorded
    /// sequence instead), their image channels weighted by
    /// [`AggregateConfig::image_loss`]; with the first round's channel
    /// weights and the count of rollouts not planned.
    fn round_sequences(
        &self,
        i: &RoundInputs<'_>,
        runs: &[TrialRun],
        a: &AggregateConfig,
    ) -> Result<(MemberData, usize)> {
        let m = &self.config.mtrnn;
        let recorded = models::sequences(i.train, i.normaliser)?;
        let weights = image_weights(i.normaliser, a.image_loss)?;
        let mut unplanned = 0;
        let mut relabelled_seqs = Vec::with_capacity(recorded.len());
        for (n, (seq, run)) in recorded.iter().zip(runs).enumerate() {
            let steps = i
                .train
                .sequence_meta(n)?
                .schedule
                .segments()
                .first()
                .context("a training sequence without segments")?
                .instruction_steps;
            let world = &self.config.data.world;
            let Some(mut motion) = relabel_motion(run, world, steps, a.relabel)? else {
                unplanned += 1;
                relabelled_seqs.push(seq.clone());
                continue;
            };
            if let Some(s) = self.shirt_frame()? {
                // The demonstrator's joints, like the recorded ones, into
                // the shirt's frame.
                let p = &run.spec.position;
                let to = super::frame::shift([p.x, p.y], s.reference);
                super::frame::move_rows(&s.robot, &mut motion.0, &to, &run.spec.label)?;
            }
            let r = relabelled(seq, run, &motion, i.normaliser)?;
            relabelled_seqs.push(match &weights {
                Some(w) => r.with_channel_weights(w.clone())?,
                None => r,
            });
        }
        let contact = (m.contact_weight != 1.0).then_some((m.contact_weight, m.contact_window));
        let (mut seqs, channel_weights) = self.member_data(i.train, i.normaliser)?;
        seqs.extend(models::with_suffixes(
            i.train,
            relabelled_seqs,
            &m.suffixes,
            contact,
        )?);
        Ok(((seqs, channel_weights), unplanned))
    }

    /// Trains every member on from `round0` on `seqs`, in turns as the
    /// first round does, and saves them.
    fn train_round(
        &self,
        i: &RoundInputs<'_>,
        round0: Vec<Mtrnn<f32>>,
        seqs: &[Sequence<f32>],
        channel_weights: Option<Vec<f64>>,
    ) -> Result<(Vec<Mtrnn<f32>>, Vec<mtrnn::TrainReport>)> {
        let m = &self.config.mtrnn;
        let members = round0.len();
        let threads = usize::from(members > 1);
        let mut trainers = Vec::with_capacity(members);
        for (k, model) in round0.into_iter().enumerate() {
            let log = member_log(k);
            i.rd.write(&log, b"")?;
            let stage = MtrnnStage {
                seed: m.member_seed(k),
                ..m.clone()
            };
            trainers.push(models::aggregate_trainer(
                model,
                &stage,
                channel_weights.clone(),
                Some(i.rd.path(&log)),
                threads,
            )?);
        }
        super::fit_and_save(i.rd, trainers, seqs, i.weights)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_training_sequence_is_rolled_out_at_its_own_position() {
        let tasks = TaskSet::table_one();
        let schedule = tasks.schedule("pattern2").unwrap();
        let layout = ChannelLayout::nextage();
        let values = vec![0.0f32; schedule.len() * layout.width()];
        let meta = sequencer::DatasetMeta {
            layout,
            sequences: vec![sequencer::SequenceMeta::new(schedule)
                .with_position(sequencer::ObjectPosition::new("p2b", 0.287, 0.012))],
            attributes: Default::default(),
        };
        let ds = Dataset::new(meta, values, None).unwrap();
        let specs = rollout_specs(&ds, &tasks, None).unwrap();
        assert_eq!(specs.len(), 1);
        let s = &specs[0];
        assert_eq!(s.pattern, "pattern2");
        assert_eq!(s.label, "rollout pattern2 at p2b");
        assert_eq!((s.position.x, s.position.y), (0.287, 0.012));
        assert_eq!(s.subtasks.len(), 4);
        assert!(s.slip.is_none() && !s.recover);
        // Shifted: within the bound on each axis, the same for the same
        // seed, another for another seed.
        let shifted = |seed| {
            let p = &rollout_specs(&ds, &tasks, Some((0.004, seed))).unwrap()[0].position;
            (p.x, p.y)
        };
        let (x, y) = shifted(7);
        assert!((x - 0.287).abs() <= 0.004 && (y - 0.012).abs() <= 0.004);
        assert!((x, y) != (0.287, 0.012));
        assert_eq!(shifted(7), (x, y));
        assert_ne!(shifted(8), (x, y));
    }
}
