//! Forward kinematics of the Nextage Open from the command line.
//!
//! Joint angles are in degrees, arms in the dataset order (RARM JOINT0..5,
//! then LARM JOINT0..5), optionally followed by the chest and the two head
//! joints:
//!
//! ```text
//! cargo run --release --example nextage_fk -- -0.6 0 -100 15.2 9.4 3.2  0.6 0 -100 -15.2 9.4 -3.2
//! cargo run --release --example nextage_fk -- --pose off
//! echo '{"rarm": [-0.6, 0, -100, 15.2, 9.4, 3.2], "larm": [0.6, 0, -100, -15.2, 9.4, -3.2], "chest": 10}' \
//!     | cargo run --release --example nextage_fk
//! ```
//!
//! With no angles and no `--pose`, a JSON document is read from stdin: either
//! an array of 12, 13 or 15 numbers (as on the command line) or an object with
//! `rarm` and `larm` (6 numbers each) or `arms` (12), and optional `chest`
//! and `head` (2 numbers). The model is the one compiled into the `nextage`
//! crate (`nextage::BUNDLED_URDF`), so the binary runs from anywhere;
//! `--urdf PATH` loads another model file instead. The output is JSON: tool
//! frame and wrist (`*ARM_JOINT5_Link`) of both arms and the head camera,
//! each as a position in metres and a 3 x 3 rotation matrix (rows), in
//! WAIST.

use std::io::Read;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{anyhow, bail, Context, Result};
use clap::Parser;
use nextage::nalgebra::Isometry3;
use nextage::{NamedPose, Nextage, NextageJoints};
use serde_json::{json, Value};

#[derive(Parser, Debug)]
#[command(
    about = "Nextage Open forward kinematics: tool points and wrists in WAIST, as JSON",
    allow_negative_numbers = true
)]
struct Args {
    /// Another URDF model file (default: the bundled Nextage Open model,
    /// compiled in from fixtures/nextage/nextage_open.urdf).
    #[arg(long)]
    urdf: Option<PathBuf>,
    /// Use a named pose instead of angles: initial, off or zero.
    #[arg(long, conflicts_with = "angles")]
    pose: Option<String>,
    /// Angles in degrees: RARM 0..5, LARM 0..5, then optionally chest and
    /// head pan, tilt (12, 13 or 15 values). Read as JSON from stdin if
    /// absent.
    angles: Vec<f64>,
}

fn from_flat(v: &[f64]) -> Result<NextageJoints> {
    if !matches!(v.len(), 12 | 13 | 15) {
        bail!(
            "expected 12 arm angles (RARM then LARM), optionally followed by chest and head \
             pan, tilt (12, 13 or 15 values); got {}",
            v.len()
        );
    }
    let mut rarm = [0.0; 6];
    let mut larm = [0.0; 6];
    rarm.copy_from_slice(&v[..6]);
    larm.copy_from_slice(&v[6..12]);
    let chest = v.get(12).copied().unwrap_or(0.0);
    let head = if v.len() == 15 {
        [v[13], v[14]]
    } else {
        [0.0; 2]
    };
    Ok(NextageJoints::from_degrees(chest, head, rarm, larm))
}

fn numbers(v: &Value, what: &str, len: usize) -> Result<Vec<f64>> {
    let arr = v
        .as_array()
        .ok_or_else(|| anyhow!("`{what}` must be an array of {len} numbers"))?;
    if arr.len() != len {
        bail!("`{what}` must have {len} numbers, got {}", arr.len());
    }
    arr.iter()
        .map(|x| {
            x.as_f64()
                .ok_or_else(|| anyhow!("`{what}` holds a non-number: {x}"))
        })
        .collect()
}

fn from_json(text: &str) -> Result<NextageJoints> {
    let v: Value = serde_json::from_str(text).context("stdin is not valid JSON")?;
    if let Some(arr) = v.as_array() {
        let n = numbers(&v, "angles", arr.len())?;
        return from_flat(&n);
    }
    let obj = v
        .as_object()
        .ok_or_else(|| anyhow!("expected a JSON array or object of joint angles in degrees"))?;
    for key in obj.keys() {
        if !matches!(key.as_str(), "rarm" | "larm" | "arms" | "chest" | "head") {
            bail!("unknown key `{key}` (expected rarm, larm, arms, chest, head)");
        }
    }
    let mut flat = match (obj.get("arms"), obj.get("rarm"), obj.get("larm")) {
        (Some(a), None, None) => numbers(a, "arms", 12)?,
        (None, Some(r), Some(l)) => {
            let mut f = numbers(r, "rarm", 6)?;
            f.extend(numbers(l, "larm", 6)?);
            f
        }
        _ => bail!("give either `arms` (12 numbers) or both `rarm` and `larm` (6 each)"),
    };
    let chest = match obj.get("chest") {
        Some(c) => c
            .as_f64()
            .ok_or_else(|| anyhow!("`chest` must be a number"))?,
        None => 0.0,
    };
    flat.push(chest);
    match obj.get("head") {
        Some(h) => flat.extend(numbers(h, "head", 2)?),
        None => flat.extend([0.0, 0.0]),
    }
    from_flat(&flat)
}

fn frame(t: &Isometry3<f64>) -> Value {
    let r = t.rotation.to_rotation_matrix();
    let m = r.matrix();
    let rows: Vec<[f64; 3]> = (0..3).map(|i| [m[(i, 0)], m[(i, 1)], m[(i, 2)]]).collect();
    let p = t.translation.vector;
    json!({ "position": [p.x, p.y, p.z], "rotation": rows })
}

fn run(args: Args) -> Result<Value> {
    let (robot, urdf) = match &args.urdf {
        Some(path) => (
            Nextage::from_urdf_file(path).with_context(|| format!("--urdf {}", path.display()))?,
            path.display().to_string(),
        ),
        None => (
            Nextage::bundled()?,
            "bundled (fixtures/nextage/nextage_open.urdf)".to_string(),
        ),
    };
    let joints = if let Some(name) = &args.pose {
        name.parse::<NamedPose>()?.joints()
    } else if !args.angles.is_empty() {
        from_flat(&args.angles)?
    } else {
        let mut text = String::new();
        std::io::stdin()
            .read_to_string(&mut text)
            .context("cannot read stdin")?;
        from_json(&text)?
    };
    let within_limits = match robot.check_limits(&joints) {
        Ok(()) => true,
        Err(e) => {
            eprintln!("warning: {e}");
            false
        }
    };
    let f = robot.forward(&joints)?;
    let (chest, head, rarm, larm) = joints.to_degrees();
    Ok(json!({
        "urdf": urdf,
        "frame": "WAIST (x forward, y left, z up; m)",
        "joints_deg": { "rarm": rarm, "larm": larm, "chest": chest, "head": head },
        "within_limits": within_limits,
        "right": { "tool": frame(&f.tool[0]), "wrist": frame(&f.wrist[0]) },
        "left": { "tool": frame(&f.tool[1]), "wrist": frame(&f.wrist[1]) },
        "head_camera": frame(&f.head_camera),
    }))
}

fn main() -> ExitCode {
    let args = Args::parse();
    match run(args) {
        Ok(v) => match serde_json::to_string_pretty(&v) {
            Ok(s) => {
                println!("{s}");
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("error: {e}");
                ExitCode::FAILURE
            }
        },
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(2)
        }
    }
}
