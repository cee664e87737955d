//! Saving and loading models (see [`crate::io`] for the file layout).

use std::collections::HashMap;
use std::path::Path;

use crate::config::MtrnnConfig;
use crate::error::Result;
use crate::float::Float;
use crate::io::{read_bytes, write_tensors, Extras, Loaded, OutTensor};
use crate::model::Mtrnn;

pub(crate) const MODEL_FORMAT: &str = "mtrnn/1";

impl<T: Float> Mtrnn<T> {
    pub(crate) fn param_tensors(&self, prefix: &str) -> Vec<OutTensor> {
        let n = self.n;
        vec![
            OutTensor::float(format!("{prefix}weights"), vec![n, n], &self.w),
            OutTensor::float(format!("{prefix}bias"), vec![n], &self.bias),
            OutTensor::float(
                format!("{prefix}init_u"),
                vec![self.config.init_rows(), n],
                &self.u0,
            ),
        ]
    }

    pub(crate) fn model_tensors(&self) -> Vec<OutTensor> {
        let n = self.n;
        let mut t = self.param_tensors("");
        t.push(OutTensor::float("tau", vec![n], &self.tau));
        t.push(OutTensor {
            name: "mask".into(),
            dtype: safetensors::Dtype::U8,
            shape: vec![n, n],
            bytes: self.mask.iter().map(|&m| m as u8).collect(),
        });
        t
    }

    pub(crate) fn model_metadata(&self, format: &str) -> HashMap<String, String> {
        let mut meta = HashMap::new();
        meta.insert("format".into(), format.into());
        meta.insert("dtype".into(), T::NAME.into());
        meta.insert(
            "config".into(),
            serde_json::to_string(&self.config).expect("config serialises"),
        );
        meta
    }

    /// Saves weights and config as safetensors, atomically.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        self.save_with_extras(path, &Extras::default())
    }

    /// Saves weights, config and caller data (for example normalisation
    /// bounds) in one file, atomically.
    pub fn save_with_extras(&self, path: impl AsRef<Path>, extras: &Extras) -> Result<()> {
        let mut tensors = self.model_tensors();
        let mut meta = self.model_metadata(MODEL_FORMAT);
        extras.append_to(&mut tensors, &mut meta)?;
        write_tensors(path.as_ref(), &tensors, meta)
    }

    /// Loads a model saved by [`Mtrnn::save`] (F32 or F64 files load into
    /// either precision). Every shape is checked against the stored config;
    /// truncated files, NaN weights and mismatches are errors.
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        Ok(Self::load_with_extras(path)?.0)
    }

    /// Loads a model and the caller data saved with it.
    pub fn load_with_extras(path: impl AsRef<Path>) -> Result<(Self, Extras)> {
        let path = path.as_ref();
        let bytes = read_bytes(path)?;
        let file = Loaded::parse(path, &bytes)?;
        let model = Self::from_loaded(&file, "")?;
        Ok((model, file.extras()?))
    }

    /// Reads the model tensors (with a name prefix) out of a parsed file.
    pub(crate) fn from_loaded(file: &Loaded<'_>, prefix: &str) -> Result<Self> {
        let format = file.meta("format")?;
        if !format.starts_with("mtrnn") {
            return Err(file.err(format!("format `{format}` is not an MTRNN file")));
        }
        let config: MtrnnConfig = serde_json::from_str(file.meta("config")?).map_err(|e| {
            file.err(format!(
                "metadata `config` is not a valid MTRNN config: {e}"
            ))
        })?;
        config
            .validate()
            .map_err(|e| file.err(format!("stored config is invalid: {e}")))?;
        let n = config.total_neurons();
        let w = file.float::<T>(&format!("{prefix}weights"), &[n, n])?;
        let bias = file.float::<T>(&format!("{prefix}bias"), &[n])?;
        let u0 = file.float::<T>(&format!("{prefix}init_u"), &[config.init_rows(), n])?;
        let tau = file.float::<f64>("tau", &[n])?;
        let mask = file.bytes("mask", &[n, n])?;
        let want_mask = config.mask()?;
        if let Some(k) = (0..n * n).find(|&k| (mask[k] != 0) != want_mask[k]) {
            return Err(file.err(format!(
                "stored mask differs from the config's connectivity at [{}][{}]",
                k / n,
                k % n
            )));
        }
        let mut i = 0;
        for g in &config.groups {
            for _ in 0..g.size {
                if (tau[i] - g.tau).abs() > 1e-6 * g.tau {
                    return Err(file.err(format!(
                        "stored tau[{i}] = {} but group `{}` has tau {}",
                        tau[i], g.name, g.tau
                    )));
                }
                i += 1;
            }
        }
        Mtrnn::from_parts(config, w, bias, u0).map_err(|e| file.err(e.to_string()))
    }
}
