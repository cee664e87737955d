//! A seed sweep of the folding experiment (`fold_shirt --sweep`): every
//! MTRNN seed with every CAE seed, one run after another, on the settings
//! the other options give.
//!
//! Each run is an ordinary run directory, `OUT/cae<C>/mtrnn<M>/`, made by
//! [`Experiment::run`] with the run's two seeds in its settings, so it can
//! be inspected, and rerun on its own, like any other
//! (`fold_shirt --config OUT/cae1/mtrnn7/config.json --out OUT/cae1/mtrnn7`).
//!
//! **Shared stages.** The data stage does not depend on either seed and the
//! CAE stage does not depend on the MTRNN seed, so the first run that makes
//! them is their source: before each later run its files and key are hard
//! linked into the run's directory (copied where the file system cannot
//! link), and the run's stage cache ([`super::rundir`]) then reuses them
//! exactly as a rerun would: the run's report shows `stage_times.data_s`
//! and `stage_times.cae_s` 0. Links are safe because every file of a run
//! directory is written to a temporary file and renamed into place: a run
//! that remakes a shared file replaces its own link, never the shared
//! contents.
//!
//! **Resuming.** A run whose `report.key.json` is valid for the run's
//! settings (the report made from the MTRNN now in the directory, its files
//! intact) is not run again; its `report.json` is read back. A sweep that
//! is killed and restarted therefore redoes only the run that was cut off
//! (and that one reuses the stages it had finished). With `--retrain`
//! every run is redone, the first one remaking the data and the CAE, the
//! first of each other CAE seed the CAE, each run its MTRNN.
//!
//! **Outputs** in `OUT`: `sweep.json` (the seeds, the base settings and
//! their digest, the machine, one [`SweepRow`] per run), `sweep.md` (the
//! rows as a table and a summary) and the figure `sweep_successes.png`
//! (not with `--no-figures`). All are written atomically; `sweep.json` and
//! `sweep.md` after every run, the figure at the end.
//!
//! The sweep only reports: it picks no seed and selects nothing on the
//! test pattern.

use std::collections::BTreeSet;
use std::path::Path;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use plotters::prelude::*;
use serde::Serialize;
use serde_json::Value;
use sha2::{Digest, Sha256};

use super::rundir::{remove_if_present, Reuse, RunDir};
use super::{Experiment, ExperimentConfig, RunOptions};
use crate::plot::{self, atomic_write, color, err, FONT};

/// MTRNN seeds of a sweep unless told otherwise: the base seed and the
/// next four.
pub const DEFAULT_MTRNN_SEEDS: usize = 5;

/// CAE seeds of a sweep unless told otherwise: the base seed and the next.
pub const DEFAULT_CAE_SEEDS: usize = 2;

/// Most runs in one sweep: far above any sensible sweep, low enough that a
/// typo cannot start one without end.
pub const MAX_RUNS: usize = 1000;

/// The format tag of `sweep.json`.
pub const FORMAT: &str = "motion-switching/sweep/1";

/// The sweep's own files in `OUT`.
pub const SWEEP_FILES: [&str; 3] = ["sweep.json", "sweep.md", "sweep_successes.png"];

/// The seeds of one axis of a sweep: `list` when given (checked: no
/// duplicates), otherwise `count` seeds (default `default`) from `base`
/// on: `base, base + 1, ..`. `flags` names the list and count options in
/// messages.
///
/// # Errors
/// When the list has a duplicate, the count is 0, or the seeds would pass
/// `u64::MAX`.
pub fn seeds(
    flags: (&str, &str),
    base: u64,
    list: &[u64],
    count: Option<usize>,
    default: usize,
) -> Result<Vec<u64>> {
    if !list.is_empty() {
        check_seeds(flags.0, list)?;
        return Ok(list.to_vec());
    }
    let n = count.unwrap_or(default);
    let given = format!(
        "{} {n}{}",
        flags.1,
        if count.is_none() {
            " (the default)"
        } else {
            ""
        }
    );
    if n == 0 {
        bail!("{given}: a sweep needs at least one seed");
    }
    if n > MAX_RUNS {
        bail!("{given}: at most {MAX_RUNS} seeds");
    }
    let Some(last) = base.checked_add(n as u64 - 1) else {
        bail!(
            "{given}: {n} seeds from {base} on would pass the largest seed, {}",
            u64::MAX
        );
    };
    Ok((base..=last).collect())
}

/// Checks a list of seeds: not empty, no seed twice.
///
/// # Errors
/// A message naming `what` and the duplicate.
pub fn check_seeds(what: &str, seeds: &[u64]) -> Result<()> {
    if seeds.is_empty() {
        bail!("{what}: a sweep needs at least one seed");
    }
    let mut seen = BTreeSet::new();
    for s in seeds {
        if !seen.insert(s) {
            bail!("{what}: seed {s} is given twice");
        }
    }
    Ok(())
}

/// What a sweep runs: every MTRNN seed with every CAE seed, on `config`.
#[derive(Clone, Debug, Serialize)]
pub struct SweepPlan {
    /// The CAE seeds, in the order they are run.
    pub cae_seeds: Vec<u64>,
    /// The MTRNN seeds, run for each CAE seed in this order.
    pub mtrnn_seeds: Vec<u64>,
    /// The settings every run starts from; each run replaces
    /// `cae.seed` and `mtrnn.seed` with its own.
    pub config: ExperimentConfig,
}

impl SweepPlan {
    /// A sweep of `cae_seeds` x `mtrnn_seeds` on `config`, checked before
    /// anything runs.
    ///
    /// # Errors
    /// When a seed list is empty or has a duplicate, there are more than
    /// [`MAX_RUNS`] runs, or a run's settings are invalid.
    pub fn new(
        config: ExperimentConfig,
        cae_seeds: Vec<u64>,
        mtrnn_seeds: Vec<u64>,
    ) -> Result<Self> {
        check_seeds("the CAE seeds", &cae_seeds)?;
        check_seeds("the MTRNN seeds", &mtrnn_seeds)?;
        let runs = cae_seeds.len().saturating_mul(mtrnn_seeds.len());
        if runs > MAX_RUNS {
            bail!(
                "{} CAE x {} MTRNN seeds is {runs} runs: at most {MAX_RUNS}",
                cae_seeds.len(),
                mtrnn_seeds.len()
            );
        }
        let plan = SweepPlan {
            cae_seeds,
            mtrnn_seeds,
            config,
        };
        for (c, m) in plan.runs() {
            plan.run_config(c, m).validate().with_context(|| {
                format!("the settings of the sweep's run {}", run_dir_name(c, m))
            })?;
        }
        Ok(plan)
    }

    /// Every run's `(cae_seed, mtrnn_seed)`, in the order they are run
    /// (CAE seed by CAE seed).
    pub fn runs(&self) -> impl Iterator<Item = (u64, u64)> + '_ {
        self.cae_seeds
            .iter()
            .flat_map(|&c| self.mtrnn_seeds.iter().map(move |&m| (c, m)))
    }

    /// How many runs.
    pub fn len(&self) -> usize {
        self.cae_seeds.len() * self.mtrnn_seeds.len()
    }

    /// Whether it has no run (never, once made by [`SweepPlan::new`]).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The settings of one run.
    pub fn run_config(&self, cae_seed: u64, mtrnn_seed: u64) -> ExperimentConfig {
        let mut c = self.config.clone();
        c.cae.seed = cae_seed;
        c.mtrnn.seed = mtrnn_seed;
        c
    }

    /// SHA-256 of the base settings as JSON (lower-case hex).
    ///
    /// # Errors
    /// When they cannot be serialised.
    pub fn config_sha256(&self) -> Result<String> {
        let bytes = serde_json::to_vec(&self.config)?;
        Ok(Sha256::digest(&bytes)
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect())
    }
}

/// A run's directory inside the sweep's, `cae<C>/mtrnn<M>`.
pub fn run_dir_name(cae_seed: u64, mtrnn_seed: u64) -> String {
    format!("cae{cae_seed}/mtrnn{mtrnn_seed}")
}

/// One run's results, as `sweep.json` holds them (read from the run's
/// `report.json`; a count or measure that report lacks is an error, a
/// measure it holds as `null` is NaN here and `null` in `sweep.json`).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SweepRow {
    /// The run's CAE seed.
    pub cae_seed: u64,
    /// The seed of the CAE training run kept, where the first stalled and
    /// the stage started afresh (`cae.seed` in `report.json`); `None` when
    /// it is `cae_seed` or the report predates fresh starts.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cae_seed_kept: Option<u64>,
    /// The run's MTRNN seed.
    pub mtrnn_seed: u64,
    /// Successful test-pattern trials (`successes` in `report.json`).
    pub test_successes: usize,
    /// Test-pattern trials (`trials`).
    pub test_trials: usize,
    /// Successful training-pattern trials (`train_successes`).
    pub train_successes: usize,
    /// Training-pattern trials (`train_trials`).
    pub train_trials: usize,
    /// Successful blind trials (`blind_successes`).
    pub blind_successes: usize,
    /// Blind trials (`blind_trials`).
    pub blind_trials: usize,
    /// Test-pattern MSE per joint per step (`mse_per_joint_step`).
    pub mse_per_joint_step: f64,
    /// Test-pattern tool-point error, cm (`tip_error_cm`).
    pub tip_error_cm: f64,
    /// The training patterns' mean grasp and release placement error, cm
    /// (`placement.train.mean_error_cm`; NaN for a report from before it
    /// was measured).
    pub train_placement_cm: f64,
    /// Slipped trials that still succeeded (`recovery.recovered`).
    pub recovered: usize,
    /// Trials where the injected slip happened (`recovery.slipped`).
    pub slipped: usize,
    /// The run's wall time, s (`wall_s`; a resumed run keeps its own).
    pub wall_s: f64,
    /// The run's directory, relative to the sweep's.
    pub dir: String,
}

impl SweepRow {
    /// The row of the run `(cae_seed, mtrnn_seed)` from its report as JSON
    /// (a `report.json`, or a [`super::Report`] serialised).
    ///
    /// # Errors
    /// When the report lacks a field or has one of another type.
    pub fn from_report(cae_seed: u64, mtrnn_seed: u64, report: &Value) -> Result<Self> {
        let field = |path: &str| -> Result<&Value> {
            path.split('.')
                .try_fold(report, |v, k| v.get(k))
                .with_context(|| format!("the report has no '{path}'"))
        };
        let count = |path: &str| -> Result<usize> {
            field(path)?
                .as_u64()
                .and_then(|n| usize::try_from(n).ok())
                .with_context(|| format!("the report's '{path}' is not a count"))
        };
        let real = |path: &str| -> Result<f64> {
            let v = field(path)?;
            if v.is_null() {
                return Ok(f64::NAN);
            }
            v.as_f64()
                .with_context(|| format!("the report's '{path}' is not a number"))
        };
        Ok(SweepRow {
            cae_seed,
            cae_seed_kept: field("cae.seed")
                .ok()
                .and_then(Value::as_u64)
                .filter(|&k| k != cae_seed),
            mtrnn_seed,
            test_successes: count("successes")?,
            test_trials: count("trials")?,
            train_successes: count("train_successes")?,
            train_trials: count("train_trials")?,
            blind_successes: count("blind_successes")?,
            blind_trials: count("blind_trials")?,
            mse_per_joint_step: real("mse_per_joint_step")?,
            tip_error_cm: real("tip_error_cm")?,
            train_placement_cm: match field("placement.train.mean_error_cm") {
                Ok(_) => real("placement.train.mean_error_cm")?,
                Err(_) => f64::NAN,
            },
            recovered: count("recovery.recovered")?,
            slipped: count("recovery.slipped")?,
            wall_s: real("wall_s")?,
            dir: run_dir_name(cae_seed, mtrnn_seed),
        })
    }
}

/// The machine a sweep ran on, for `sweep.json` and `sweep.md`.
#[derive(Clone, Debug, Serialize)]
pub struct Machine {
    /// The CPU model (`model name` in `/proc/cpuinfo`), where known.
    pub cpu: Option<String>,
    /// Whether the CPU has AVX-512F.
    pub avx512f: bool,
    /// Whether it has AVX2.
    pub avx2: bool,
    /// Logical CPUs this process may use.
    pub logical_cpus: usize,
}

impl Machine {
    /// This machine.
    pub fn this() -> Self {
        let cpu = std::fs::read_to_string("/proc/cpuinfo").ok().and_then(|t| {
            t.lines()
                .filter_map(|l| l.split_once(':'))
                .find(|(k, _)| k.trim() == "model name")
                .map(|(_, v)| v.trim().to_string())
        });
        #[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
        let (avx512f, avx2) = (
            std::arch::is_x86_feature_detected!("avx512f"),
            std::arch::is_x86_feature_detected!("avx2"),
        );
        #[cfg(not(any(target_arch = "x86", target_arch = "x86_64")))]
        let (avx512f, avx2) = (false, false);
        Machine {
            cpu,
            avx512f,
            avx2,
            logical_cpus: std::thread::available_parallelism().map_or(1, |n| n.get()),
        }
    }

    /// One line: the model, its vector extensions and CPU count.
    pub fn describe(&self) -> String {
        let yes = |b: bool| if b { "yes" } else { "no" };
        format!(
            "{} (avx512f: {}, avx2: {}), {} logical CPUs",
            self.cpu.as_deref().unwrap_or("unknown CPU"),
            yes(self.avx512f),
            yes(self.avx2),
            self.logical_cpus
        )
    }
}

/// `sweep.json`.
#[derive(Serialize)]
struct SweepFile<'a> {
    format: &'static str,
    /// Whether every run of the plan is in `runs`.
    complete: bool,
    cae_seeds: &'a [u64],
    mtrnn_seeds: &'a [u64],
    config_sha256: String,
    config: &'a ExperimentConfig,
    machine: &'a Machine,
    runs: &'a [SweepRow],
}

/// Runs the sweep into `options.out` (see the module's documentation) and
/// returns its rows, in the plan's order. `options.retrain` redoes every
/// run; `options.figures` applies to each run and to the sweep's figure.
///
/// # Errors
/// When a run fails (the rows so far are in `sweep.json`), or a file cannot
/// be written.
pub fn run(plan: &SweepPlan, options: &RunOptions) -> Result<Vec<SweepRow>> {
    let root = RunDir::create(&options.out)?;
    let machine = Machine::this();
    let t_all = Instant::now();
    println!(
        "sweep: {} ({} x {}), one after another, in {}",
        counted(plan.len(), "run"),
        counted(plan.cae_seeds.len(), "CAE seed"),
        counted(plan.mtrnn_seeds.len(), "MTRNN seed"),
        root.root().display()
    );
    let mut rows: Vec<SweepRow> = Vec::with_capacity(plan.len());
    let mut data_source: Option<RunDir> = None;
    for &cae_seed in &plan.cae_seeds {
        let mut cae_source: Option<RunDir> = None;
        for &mtrnn_seed in &plan.mtrnn_seeds {
            let config = plan.run_config(cae_seed, mtrnn_seed);
            let name = run_dir_name(cae_seed, mtrnn_seed);
            let rd = RunDir::create(root.path(&name))?;
            let k = rows.len() + 1;
            let finished = if options.retrain {
                None
            } else {
                finished_row(&rd, &config, cae_seed, mtrnn_seed)?
            };
            let (row, how) = match finished {
                Some(row) => (row, "resumed: its report.key.json is valid, not rerun"),
                None => {
                    let sources = Sources {
                        data: data_source.as_ref(),
                        cae: cae_source.as_ref(),
                    };
                    let at = (k, plan.len());
                    let row = run_one(
                        &root,
                        &rd,
                        &config,
                        (cae_seed, mtrnn_seed),
                        sources,
                        at,
                        options,
                    )?;
                    (row, "ran")
                }
            };
            if data_source.is_none() && rd.check("data", &config.data, &[])? == Reuse::Valid {
                data_source = Some(rd.clone());
            }
            if cae_source.is_none() && rd.check("cae", &config.cae, &["data"])? == Reuse::Valid {
                cae_source = Some(rd.clone());
            }
            println!("sweep [{k}/{}] {} ({how})", plan.len(), row_line(&row));
            rows.push(row);
            write_tables(&root, plan, &machine, &rows)?;
        }
    }
    if options.figures {
        figure(&root.path(SWEEP_FILES[2]), plan, &rows)?;
    }
    println!(
        "\nsweep: {} ({:.0} s for this invocation)",
        summary(&rows),
        t_all.elapsed().as_secs_f64()
    );
    println!("sweep: wrote {}", root.path(SWEEP_FILES[1]).display());
    Ok(rows)
}

/// The run directories that made the stages a run shares.
#[derive(Clone, Copy)]
struct Sources<'a> {
    data: Option<&'a RunDir>,
    cae: Option<&'a RunDir>,
}

/// Runs one run of the sweep in `rd`, sharing the stages `sources` made;
/// `at` is its place in the sweep, `(k, of)`, for the progress line.
fn run_one(
    root: &RunDir,
    rd: &RunDir,
    config: &ExperimentConfig,
    (cae_seed, mtrnn_seed): (u64, u64),
    sources: Sources<'_>,
    at: (usize, usize),
    options: &RunOptions,
) -> Result<SweepRow> {
    let mut run_options = RunOptions {
        out: rd.root().to_path_buf(),
        ..options.clone()
    };
    // The first run of a retraining sweep remakes every stage; the others
    // get the shared ones and remake the rest by deleting their keys.
    let mut shared = Vec::new();
    if !(options.retrain && sources.data.is_none()) {
        run_options.retrain = false;
        if let Some(src) = sources.data {
            share(src, rd, "data")?;
            shared.push(("data", src));
        }
        if let Some(src) = sources.cae {
            share(src, rd, "cae")?;
            shared.push(("CAE", src));
        } else if options.retrain {
            rd.begin("cae")?;
        }
        if options.retrain {
            rd.begin("mtrnn")?;
        }
    }
    let from: Vec<String> = shared
        .iter()
        .map(|(what, src)| format!("{what} from {}", relative(src.root(), root.root())))
        .collect();
    println!(
        "\nsweep [{}/{}]: CAE seed {cae_seed}, MTRNN seed {mtrnn_seed} in {}{}",
        at.0,
        at.1,
        rd.root().display(),
        if from.is_empty() {
            String::new()
        } else {
            format!(" (linked: {})", from.join(", "))
        }
    );
    let name = run_dir_name(cae_seed, mtrnn_seed);
    let report = Experiment::new(config.clone(), run_options)
        .run()
        .with_context(|| format!("the sweep's run {name}"))?;
    SweepRow::from_report(cae_seed, mtrnn_seed, &serde_json::to_value(&report)?)
}

/// The row of a run that is already finished: its report key valid for
/// `config`, its `report.json` readable. `None` (with the reason printed
/// where there is a report) when it has to run.
fn finished_row(
    rd: &RunDir,
    config: &ExperimentConfig,
    cae_seed: u64,
    mtrnn_seed: u64,
) -> Result<Option<SweepRow>> {
    let name = run_dir_name(cae_seed, mtrnn_seed);
    match rd.check("report", config, &["mtrnn"])? {
        Reuse::Valid => {}
        Reuse::Stale(why) => {
            if rd.key("report").is_some() {
                println!("sweep: rerunning {name}: {why}");
            }
            return Ok(None);
        }
    }
    let path = rd.path("report.json");
    let read = std::fs::read_to_string(&path)
        .map_err(anyhow::Error::from)
        .and_then(|t| Ok(serde_json::from_str::<Value>(&t)?))
        .and_then(|v| SweepRow::from_report(cae_seed, mtrnn_seed, &v));
    match read {
        Ok(row) => Ok(Some(row)),
        Err(e) => {
            println!(
                "sweep: rerunning {name}: {} cannot be read back ({e:#})",
                path.display()
            );
            Ok(None)
        }
    }
}

/// Gives `dst` the stage `stage` of `src`: deletes `dst`'s key of it, links
/// (or copies) every file `src`'s key lists, then its key, last, as a
/// stage is written.
fn share(src: &RunDir, dst: &RunDir, stage: &str) -> Result<()> {
    let key = src
        .key(stage)
        .with_context(|| format!("{} has no readable {stage} key", src.root().display()))?;
    dst.begin(stage)?;
    let key_file = format!("{stage}.key.json");
    for name in key
        .files
        .keys()
        .map(String::as_str)
        .chain([key_file.as_str()])
    {
        link_or_copy(&src.path(name), &dst.path(name))?;
    }
    Ok(())
}

/// Replaces `dst` with a hard link to `src`, or a copy where linking fails
/// (another file system, or none that links): made under a temporary name
/// beside `dst`, then renamed onto it.
fn link_or_copy(src: &Path, dst: &Path) -> Result<()> {
    let name = dst
        .file_name()
        .with_context(|| format!("{} names no file", dst.display()))?;
    let tmp = dst.with_file_name(format!(".{}.sweep-link", name.to_string_lossy()));
    remove_if_present(&tmp)?;
    if std::fs::hard_link(src, &tmp).is_err() {
        std::fs::copy(src, &tmp)
            .with_context(|| format!("copying {} to {}", src.display(), tmp.display()))?;
        std::fs::File::open(&tmp)
            .and_then(|f| f.sync_all())
            .with_context(|| format!("syncing {}", tmp.display()))?;
    }
    std::fs::rename(&tmp, dst)
        .with_context(|| format!("renaming {} to {}", tmp.display(), dst.display()))?;
    // Where `dst` already was that very file, the rename did nothing.
    remove_if_present(&tmp)
}

fn relative(p: &Path, root: &Path) -> String {
    p.strip_prefix(root)
        .unwrap_or(p)
        .to_string_lossy()
        .into_owned()
}

/// Writes `sweep.json` and `sweep.md` for the rows so far.
fn write_tables(
    root: &RunDir,
    plan: &SweepPlan,
    machine: &Machine,
    rows: &[SweepRow],
) -> Result<()> {
    let file = SweepFile {
        format: FORMAT,
        complete: rows.len() == plan.len(),
        cae_seeds: &plan.cae_seeds,
        mtrnn_seeds: &plan.mtrnn_seeds,
        config_sha256: plan.config_sha256()?,
        config: &plan.config,
        machine,
        runs: rows,
    };
    atomic_write(
        &root.path(SWEEP_FILES[0]),
        serde_json::to_string_pretty(&file)?.as_bytes(),
    )?;
    atomic_write(
        &root.path(SWEEP_FILES[1]),
        markdown(plan, machine, rows)?.as_bytes(),
    )
}

fn real(x: f64, digits: usize) -> String {
    if x.is_finite() {
        format!("{x:.digits$}")
    } else {
        "-".into()
    }
}

fn ratio(k: usize, n: usize) -> String {
    if n == 0 {
        "-".into()
    } else {
        format!("{k}/{n}")
    }
}

/// `n thing` or `n things`.
fn counted(n: usize, thing: &str) -> String {
    format!("{n} {thing}{}", if n == 1 { "" } else { "s" })
}

/// A row's figures as the table and the progress line show them: test,
/// training patterns, blind, MSE, tool-point error, training-pattern
/// placement error, recovery, wall time.
fn cells(r: &SweepRow) -> [String; 8] {
    [
        ratio(r.test_successes, r.test_trials),
        ratio(r.train_successes, r.train_trials),
        ratio(r.blind_successes, r.blind_trials),
        real(r.mse_per_joint_step, 5),
        real(r.tip_error_cm, 2),
        real(r.train_placement_cm, 2),
        ratio(r.recovered, r.slipped),
        real(r.wall_s, 1),
    ]
}

/// One run on one line.
fn row_line(r: &SweepRow) -> String {
    let [test, train, blind, mse, tip, placement, recovery, wall] = cells(r);
    format!(
        "CAE {} MTRNN {}: test {test}, training patterns {train} (placement {placement} cm), blind {blind}, MSE {mse}, tip {tip} cm, recovery {recovery}, {wall} s ({})",
        r.cae_seed, r.mtrnn_seed, r.dir
    )
}

/// `min / mean / max` of a count over the rows, with its largest
/// denominator.
fn spread(rows: &[SweepRow], f: impl Fn(&SweepRow) -> (usize, usize)) -> String {
    let v: Vec<(usize, usize)> = rows.iter().map(f).collect();
    let (Some(lo), Some(hi)) = (v.iter().map(|p| p.0).min(), v.iter().map(|p| p.0).max()) else {
        return "-".into();
    };
    let mean = v.iter().map(|p| p.0 as f64).sum::<f64>() / v.len() as f64;
    let of = v.iter().map(|p| p.1).max().unwrap_or(0);
    format!("{lo} / {mean:.1} / {hi} of {of}")
}

/// The largest finite value of a measure, with its run.
fn worst(rows: &[SweepRow], f: impl Fn(&SweepRow) -> f64, digits: usize, unit: &str) -> String {
    rows.iter()
        .filter(|r| f(r).is_finite())
        .max_by(|a, b| f(a).total_cmp(&f(b)))
        .map_or_else(
            || "-".into(),
            |r| format!("{}{unit} ({})", real(f(r), digits), r.dir),
        )
}

/// The summary line: spreads of the success counts, worst errors, worst
/// recovery.
fn summary(rows: &[SweepRow]) -> String {
    let recovery = rows
        .iter()
        .filter(|r| r.slipped > 0)
        .min_by(|a, b| {
            let q = |r: &SweepRow| r.recovered as f64 / r.slipped as f64;
            q(a).total_cmp(&q(b))
        })
        .map_or_else(
            || "- (no slip happened)".into(),
            |r| format!("{} ({})", ratio(r.recovered, r.slipped), r.dir),
        );
    format!(
        "{}: test successes min / mean / max {}; training-pattern successes {}; worst MSE per joint per step {}; worst tool-point error {}; worst recovery {}",
        counted(rows.len(), "run"),
        spread(rows, |r| (r.test_successes, r.test_trials)),
        spread(rows, |r| (r.train_successes, r.train_trials)),
        worst(rows, |r| r.mse_per_joint_step, 5, ""),
        worst(rows, |r| r.tip_error_cm, 2, " cm"),
        recovery
    )
}

/// `sweep.md`: what was swept, a table of the rows, the summary, the
/// machine.
fn markdown(plan: &SweepPlan, machine: &Machine, rows: &[SweepRow]) -> Result<String> {
    let list = |s: &[u64]| s.iter().map(u64::to_string).collect::<Vec<_>>().join(", ");
    let mut md = format!(
        "# Seed sweep\n\n{} ({}) x {} ({}) = {}, {} finished. \
         Each run is a run directory `cae<C>/mtrnn<M>/` here; every run starts from the \
         same settings (SHA-256 of the base config in `sweep.json`: `{}`), only its two \
         seeds differ. The data stage is made once and the CAE once per CAE seed, and \
         shared. Nothing here selects on the test pattern: every run is reported.\n\n",
        counted(plan.cae_seeds.len(), "CAE seed"),
        list(&plan.cae_seeds),
        counted(plan.mtrnn_seeds.len(), "MTRNN seed"),
        list(&plan.mtrnn_seeds),
        counted(plan.len(), "run"),
        rows.len(),
        plan.config_sha256()?
    );
    md.push_str(
        "| CAE seed | MTRNN seed | test | training patterns | blind | MSE per joint per step | tool-point error (cm) | training-pattern placement error (cm) | recovered / slipped | wall (s) | run |\n\
         |---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        let cae = match r.cae_seed_kept {
            Some(k) => format!("{} (stalled; {k} kept)", r.cae_seed),
            None => r.cae_seed.to_string(),
        };
        md.push_str(&format!(
            "| {cae} | {} | {} | `{}` |\n",
            r.mtrnn_seed,
            cells(r).join(" | "),
            r.dir
        ));
    }
    let total: f64 = rows
        .iter()
        .map(|r| r.wall_s)
        .filter(|w| w.is_finite())
        .sum();
    md.push_str(&format!(
        "\n**Summary** over {}.\n\nThe runs' wall times add up to {total:.0} s; they ran one after another on {}.\n",
        summary(rows),
        machine.describe()
    ));
    Ok(md)
}

/// How a panel counts a row: (successes, trials).
type Count = fn(&SweepRow) -> (usize, usize);

/// `sweep_successes.png`: a dot per run, test-pattern successes (left) and
/// training-pattern successes (right) against the MTRNN seed, coloured by
/// CAE seed, with each CAE seed's mean dashed.
fn figure(path: &Path, plan: &SweepPlan, rows: &[SweepRow]) -> Result<()> {
    let panels: [(&str, Count); 2] = [
        ("test pattern", |r| (r.test_successes, r.test_trials)),
        ("training patterns", |r| (r.train_successes, r.train_trials)),
    ];
    plot::png(path, 1400, 620, |root| {
        let (head, body) = root.split_vertically(50);
        head.draw(&Text::new(
            format!(
                "Seed sweep: successes per run ({} CAE x {} MTRNN seeds; dashed: mean per CAE seed)",
                plan.cae_seeds.len(),
                plan.mtrnn_seeds.len()
            ),
            (20, 12),
            (FONT, 24),
        ))
        .map_err(err)?;
        for (area, (what, get)) in body.split_evenly((1, 2)).iter().zip(panels) {
            success_panel(area, plan, rows, what, get)?;
        }
        Ok(())
    })
}

/// One panel of the sweep's figure: each run's successes by MTRNN seed, a
/// colour and a dashed mean per CAE seed.
fn success_panel(
    area: &DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>,
    plan: &SweepPlan,
    rows: &[SweepRow],
    what: &str,
    get: Count,
) -> Result<()> {
    let n = plan.mtrnn_seeds.len();
    let seed_label = |x: &f64| {
        let i = x.round();
        if (x - i).abs() < 1e-6 && i >= 0.0 {
            plan.mtrnn_seeds
                .get(i as usize)
                .map_or_else(String::new, u64::to_string)
        } else {
            String::new()
        }
    };
    let of = rows.iter().map(|r| get(r).1).max().unwrap_or(0).max(1);
    let mut chart = ChartBuilder::on(area)
        .caption(format!("{what}: successes of {of}"), (FONT, 18))
        .margin(12)
        .x_label_area_size(44)
        .y_label_area_size(50)
        .build_cartesian_2d(-0.5f64..(n as f64 - 0.5), -0.5f64..(of as f64 + 0.5))
        .map_err(err)?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .light_line_style(WHITE)
        .x_labels(n + 1)
        .y_labels((of + 1).min(13))
        .x_label_formatter(&seed_label)
        .y_label_formatter(&count_label)
        .x_desc("MTRNN seed")
        .y_desc("successes")
        .label_style((FONT, 14))
        .axis_desc_style((FONT, 15))
        .draw()
        .map_err(err)?;
    for (k, &cae) in plan.cae_seeds.iter().enumerate() {
        draw_cae_runs(&mut chart, plan, rows, get, k, cae)?;
    }
    // The legend in the half the dots leave free (most runs succeed
    // often, so usually the lower one).
    let high = rows.iter().filter(|r| 2 * get(r).0 > of).count();
    let corner = if 2 * high >= rows.len() {
        SeriesLabelPosition::LowerRight
    } else {
        SeriesLabelPosition::UpperRight
    };
    chart
        .configure_series_labels()
        .position(corner)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font((FONT, 14))
        .draw()
        .map_err(err)?;
    Ok(())
}

/// A success count's axis label: whole counts only.
fn count_label(y: &f64) -> String {
    if (y - y.round()).abs() < 1e-6 && *y >= 0.0 {
        format!("{y:.0}")
    } else {
        String::new()
    }
}

/// The chart of [`success_panel`].
type SuccessChart<'a, 'b> = ChartContext<
    'a,
    BitMapBackend<'b>,
    Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
>;

/// The runs of CAE seed `cae` (the `k`-th) on `chart`: a dot per run,
/// shifted sideways by the CAE's place among the sweep's, and their mean
/// dashed; nothing when none of its runs has finished.
fn draw_cae_runs(
    chart: &mut SuccessChart<'_, '_>,
    plan: &SweepPlan,
    rows: &[SweepRow],
    get: Count,
    k: usize,
    cae: u64,
) -> Result<()> {
    let (n, m) = (plan.mtrnn_seeds.len(), plan.cae_seeds.len());
    let off = if m > 1 {
        (k as f64 / (m - 1) as f64 - 0.5) * 0.3
    } else {
        0.0
    };
    let pts: Vec<(f64, f64)> = rows
        .iter()
        .filter(|r| r.cae_seed == cae)
        .filter_map(|r| {
            let i = plan.mtrnn_seeds.iter().position(|&s| s == r.mtrnn_seed)?;
            Some((i as f64 + off, get(r).0 as f64))
        })
        .collect();
    if pts.is_empty() {
        return Ok(());
    }
    let c = color(k);
    chart
        .draw_series(pts.iter().map(|&p| Circle::new(p, 7, c.filled())))
        .map_err(err)?
        .label(format!("CAE seed {cae}"))
        .legend(move |(x, y)| Circle::new((x, y), 6, c.filled()));
    let mean = pts.iter().map(|p| p.1).sum::<f64>() / pts.len() as f64;
    chart
        .draw_series(DashedLineSeries::new(
            vec![(-0.5, mean), (n as f64 - 0.5, mean)],
            8,
            5,
            c.stroke_width(2),
        ))
        .map_err(err)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeds_come_from_a_list_or_a_count_from_the_base() {
        let flags = ("--list", "--count");
        assert_eq!(seeds(flags, 7, &[], None, 5).unwrap(), [7, 8, 9, 10, 11]);
        assert_eq!(seeds(flags, 1, &[], Some(1), 2).unwrap(), [1]);
        assert_eq!(seeds(flags, 1, &[9, 3], Some(4), 2).unwrap(), [9, 3]);
        let e = |r: Result<Vec<u64>>| format!("{:#}", r.unwrap_err());
        assert!(e(seeds(flags, 1, &[3, 9, 3], None, 2)).contains("seed 3 is given twice"));
        assert!(e(seeds(flags, 1, &[], Some(0), 2)).contains("--count 0"));
        assert!(e(seeds(flags, u64::MAX - 1, &[], None, 3)).contains("(the default)"));
        assert_eq!(
            seeds(flags, u64::MAX - 1, &[], Some(2), 3).unwrap().len(),
            2
        );
        let plan = |c: Vec<u64>, m: Vec<u64>| SweepPlan::new(ExperimentConfig::quick(), c, m);
        assert!(plan(vec![], vec![7]).is_err());
        assert!(plan(vec![1, 1], vec![7]).is_err());
        let p = plan(vec![2, 1], vec![8, 7]).unwrap();
        assert_eq!(
            p.runs().collect::<Vec<_>>(),
            [(2, 8), (2, 7), (1, 8), (1, 7)]
        );
        assert_eq!(p.run_config(2, 8).cae.seed, 2);
        assert_eq!(p.run_config(2, 8).mtrnn.seed, 8);
    }

    fn row(
        cae: u64,
        mtrnn: u64,
        test: usize,
        train: usize,
        mse: f64,
        rec: (usize, usize),
    ) -> SweepRow {
        SweepRow {
            cae_seed: cae,
            cae_seed_kept: None,
            mtrnn_seed: mtrnn,
            test_successes: test,
            test_trials: 4,
            train_successes: train,
            train_trials: 6,
            blind_successes: 1,
            blind_trials: 2,
            mse_per_joint_step: mse,
            tip_error_cm: mse * 1000.0,
            train_placement_cm: mse * 500.0,
            recovered: rec.0,
            slipped: rec.1,
            wall_s: 10.0,
            dir: run_dir_name(cae, mtrnn),
        }
    }

    #[test]
    fn the_summary_names_the_spread_and_the_worst_runs() {
        let rows = [
            row(1, 7, 3, 6, 0.002, (2, 2)),
            row(1, 8, 0, 4, f64::NAN, (1, 3)),
            row(2, 7, 4, 5, 0.004, (0, 0)),
            row(2, 8, 1, 2, 0.001, (1, 2)),
        ];
        let s = summary(&rows);
        assert!(
            s.contains("test successes min / mean / max 0 / 2.0 / 4 of 4"),
            "{s}"
        );
        assert!(
            s.contains("training-pattern successes 2 / 4.2 / 6 of 6"),
            "{s}"
        );
        assert!(
            s.contains("worst MSE per joint per step 0.00400 (cae2/mtrnn7)"),
            "{s}"
        );
        assert!(
            s.contains("worst tool-point error 4.00 cm (cae2/mtrnn7)"),
            "{s}"
        );
        assert!(s.contains("worst recovery 1/3 (cae1/mtrnn8)"), "{s}");
        let plan = SweepPlan::new(ExperimentConfig::quick(), vec![1, 2], vec![7, 8]).unwrap();
        let md = markdown(&plan, &Machine::this(), &rows).unwrap();
        assert_eq!(
            md.lines()
                .filter(|l| l.starts_with("| ") && l.ends_with("` |"))
                .count(),
            4
        );
        assert!(
            md.contains("| 1 | 8 | 0/4 | 4/6 | 1/2 | - | - | - | 1/3 | 10.0 | `cae1/mtrnn8` |"),
            "{md}"
        );
        assert!(
            md.contains("| 2 | 7 | 4/4 | 5/6 | 1/2 | 0.00400 | 4.00 | 2.00 | - |"),
            "{md}"
        );
        let d = tempfile::tempdir().unwrap();
        let png = d.path().join("sweep_successes.png");
        figure(&png, &plan, &rows).unwrap();
        assert!(std::fs::read(&png).unwrap().starts_with(b"\x89PNG"));
    }

    #[test]
    fn a_row_names_the_cae_seed_kept_after_a_stall() {
        let mut report = serde_json::to_value(row(1, 7, 4, 6, 0.001, (3, 3))).unwrap();
        // A report's own names for the row's fields.
        let o = report.as_object_mut().unwrap();
        for (from, to) in [("test_successes", "successes"), ("test_trials", "trials")] {
            let v = o.remove(from).unwrap();
            o.insert(to.into(), v);
        }
        o.insert(
            "recovery".into(),
            serde_json::json!({"recovered": 3, "slipped": 3}),
        );
        let plain = SweepRow::from_report(1, 7, &report).unwrap();
        assert_eq!(plain.cae_seed_kept, None);
        report["cae"] = serde_json::json!({"seed": 1});
        assert_eq!(
            SweepRow::from_report(1, 7, &report).unwrap().cae_seed_kept,
            None
        );
        report["cae"] = serde_json::json!({"seed": 1001});
        let kept = SweepRow::from_report(1, 7, &report).unwrap();
        assert_eq!(kept.cae_seed_kept, Some(1001));
        let json = serde_json::to_value(&kept).unwrap();
        assert_eq!(json["cae_seed_kept"], 1001);
        assert!(serde_json::to_value(&plain)
            .unwrap()
            .get("cae_seed_kept")
            .is_none());
        let plan = SweepPlan::new(ExperimentConfig::quick(), vec![1], vec![7]).unwrap();
        let md = markdown(&plan, &Machine::this(), &[kept]).unwrap();
        assert!(md.contains("| 1 (stalled; 1001 kept) | 7 | 4/4 |"), "{md}");
    }
}
