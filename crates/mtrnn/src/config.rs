//! The network's shape, as serde data: neuron groups with their time
//! constants, the block connectivity, which initial states are learnable,
//! and named ranges of the IO channels.

use std::ops::Range;

use serde::{Deserialize, Serialize};

use crate::error::MtrnnError;

/// One group of neurons sharing a time constant.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GroupConfig {
    /// Unique name, e.g. `"IO"`, `"Cf"`, `"Cs"`.
    pub name: String,
    /// Number of neurons.
    pub size: usize,
    /// Time constant tau (>= 1). tau = 1 makes the neuron memoryless.
    pub tau: f64,
}

impl GroupConfig {
    /// A group of `size` neurons with time constant `tau`.
    pub fn new(name: impl Into<String>, size: usize, tau: f64) -> Self {
        Self {
            name: name.into(),
            size,
            tau,
        }
    }
}

/// A directed block connection: every neuron of `from` feeds every neuron of
/// `to`.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Connection {
    /// Source group.
    pub from: String,
    /// Target group.
    pub to: String,
}

impl Connection {
    /// `from -> to`.
    pub fn new(from: impl Into<String>, to: impl Into<String>) -> Self {
        Self {
            from: from.into(),
            to: to.into(),
        }
    }
}

/// How many learnable initial states the model holds.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum InitMode {
    /// One initial state shared by every sequence.
    Shared,
    /// One initial state per training sequence (the sequence's index in the
    /// training set selects it).
    PerSequence(usize),
}

/// A named, contiguous range of IO channels (for example `joints`,
/// `grippers`, `image`, `instruction`). Input mixing, noise and loss weights
/// are set per channel group.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ChannelGroup {
    /// Name, unique among channel groups.
    pub name: String,
    /// Number of channels.
    pub size: usize,
}

impl ChannelGroup {
    /// A channel group of `size` channels.
    pub fn new(name: impl Into<String>, size: usize) -> Self {
        Self {
            name: name.into(),
            size,
        }
    }
}

/// The complete network configuration. The first group is the IO group: its
/// neurons receive the external input and their activations are the outputs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MtrnnConfig {
    /// Neuron groups, IO first.
    pub groups: Vec<GroupConfig>,
    /// Block connections (the mask). Anything not listed is absent.
    pub connections: Vec<Connection>,
    /// Groups whose initial internal state u(0) is learnable (never IO).
    pub learnable_init: Vec<String>,
    /// Shared or per-sequence initial states.
    pub init_mode: InitMode,
    /// Named ranges of the IO channels; sizes must sum to the IO size.
    pub io_channels: Vec<ChannelGroup>,
    /// Initial weights are uniform in +-`weight_scale / sqrt(fan_in)`.
    pub weight_scale: f64,
}

impl Default for MtrnnConfig {
    /// The paper's network: IO 27 (tau 1), Cf 80 (tau 5), Cs 20 (tau 70),
    /// Yamashita-Tani connectivity, learnable shared Cs(0).
    fn default() -> Self {
        Self::three_level(27, 80, 20, 1.0, 5.0, 70.0)
    }
}

impl MtrnnConfig {
    /// The classic three-level MTRNN (`IO`, `Cf`, `Cs`) with Yamashita and
    /// Tani's connectivity (see [`MtrnnConfig::yamashita_tani`]), a learnable
    /// shared `Cs(0)`, and one channel group `io` spanning every input.
    pub fn three_level(
        io: usize,
        fast: usize,
        slow: usize,
        tau_io: f64,
        tau_fast: f64,
        tau_slow: f64,
    ) -> Self {
        Self {
            groups: vec![
                GroupConfig::new("IO", io, tau_io),
                GroupConfig::new("Cf", fast, tau_fast),
                GroupConfig::new("Cs", slow, tau_slow),
            ],
            connections: Self::yamashita_tani("IO", "Cf", "Cs"),
            learnable_init: vec!["Cs".into()],
            init_mode: InitMode::Shared,
            io_channels: vec![ChannelGroup::new("io", io)],
            weight_scale: 1.0,
        }
    }

    /// Yamashita and Tani's mask: IO->Cf, Cf->IO, Cf<->Cf, Cf<->Cs, Cs<->Cs;
    /// no IO<->Cs and no IO->IO.
    pub fn yamashita_tani(io: &str, fast: &str, slow: &str) -> Vec<Connection> {
        vec![
            Connection::new(io, fast),
            Connection::new(fast, io),
            Connection::new(fast, fast),
            Connection::new(fast, slow),
            Connection::new(slow, fast),
            Connection::new(slow, slow),
        ]
    }

    /// Replaces the IO channel groups (builder style).
    pub fn with_io_channels(mut self, channels: Vec<ChannelGroup>) -> Self {
        self.io_channels = channels;
        self
    }

    /// Sets the initial-state mode (builder style).
    pub fn with_init_mode(mut self, mode: InitMode) -> Self {
        self.init_mode = mode;
        self
    }

    /// Sets the groups with learnable initial state (builder style).
    pub fn with_learnable_init(mut self, groups: &[&str]) -> Self {
        self.learnable_init = groups.iter().map(|s| s.to_string()).collect();
        self
    }

    /// Total neuron count.
    pub fn total_neurons(&self) -> usize {
        self.groups.iter().map(|g| g.size).sum()
    }

    /// Size of the IO group (the input and output width).
    pub fn io_size(&self) -> usize {
        self.groups.first().map_or(0, |g| g.size)
    }

    /// Index range of a neuron group.
    pub fn group_range(&self, name: &str) -> Result<Range<usize>, MtrnnError> {
        let mut start = 0;
        for g in &self.groups {
            if g.name == name {
                return Ok(start..start + g.size);
            }
            start += g.size;
        }
        Err(MtrnnError::UnknownGroup(name.to_string()))
    }

    /// Index range of an IO channel group.
    pub fn channel_range(&self, name: &str) -> Result<Range<usize>, MtrnnError> {
        let mut start = 0;
        for g in &self.io_channels {
            if g.name == name {
                return Ok(start..start + g.size);
            }
            start += g.size;
        }
        Err(MtrnnError::UnknownChannelGroup(name.to_string()))
    }

    /// Number of initial-state rows (1 when shared).
    pub fn init_rows(&self) -> usize {
        match self.init_mode {
            InitMode::Shared => 1,
            InitMode::PerSequence(n) => n,
        }
    }

    /// Checks the configuration and says what is wrong.
    pub fn validate(&self) -> Result<(), MtrnnError> {
        let bad = |m: String| Err(MtrnnError::Config(m));
        if self.groups.len() < 2 {
            return bad("need at least an IO group and one context group".into());
        }
        for (i, g) in self.groups.iter().enumerate() {
            if g.name.is_empty() {
                return bad(format!("group {i} has an empty name"));
            }
            if self.groups[..i].iter().any(|h| h.name == g.name) {
                return bad(format!("group name `{}` is used twice", g.name));
            }
            if g.size == 0 {
                return bad(format!("group `{}` has no neurons", g.name));
            }
            if !(g.tau.is_finite() && g.tau >= 1.0) {
                return bad(format!(
                    "group `{}` has tau {}; tau must be finite and >= 1",
                    g.name, g.tau
                ));
            }
        }
        for c in &self.connections {
            self.group_range(&c.from)?;
            self.group_range(&c.to)?;
        }
        let io = &self.groups[0].name;
        for l in &self.learnable_init {
            self.group_range(l)?;
            if l == io {
                return bad(format!(
                    "the IO group `{io}` cannot have a learnable initial state (its state is the input)"
                ));
            }
        }
        if let InitMode::PerSequence(0) = self.init_mode {
            return bad("per-sequence initial states need at least one sequence".into());
        }
        let total: usize = self.io_channels.iter().map(|c| c.size).sum();
        if total != self.io_size() {
            return bad(format!(
                "IO channel groups cover {total} channels but the IO group has {}",
                self.io_size()
            ));
        }
        for (i, c) in self.io_channels.iter().enumerate() {
            if self.io_channels[..i].iter().any(|d| d.name == c.name) {
                return bad(format!("channel group `{}` is used twice", c.name));
            }
        }
        if !(self.weight_scale.is_finite() && self.weight_scale >= 0.0) {
            return bad(format!(
                "weight_scale {} is not a finite non-negative number",
                self.weight_scale
            ));
        }
        Ok(())
    }

    /// The connectivity as a dense `N x N` mask, row = target neuron,
    /// column = source neuron.
    pub fn mask(&self) -> Result<Vec<bool>, MtrnnError> {
        let n = self.total_neurons();
        let mut m = vec![false; n * n];
        for c in &self.connections {
            let from = self.group_range(&c.from)?;
            let to = self.group_range(&c.to)?;
            for i in to.clone() {
                for j in from.clone() {
                    m[i * n + j] = true;
                }
            }
        }
        Ok(m)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_default_is_valid_and_masked() {
        let c = MtrnnConfig::default();
        c.validate().unwrap();
        assert_eq!(c.total_neurons(), 127);
        let m = c.mask().unwrap();
        let n = 127;
        let (io, cf, cs) = (0, 27, 107);
        assert!(!m[io * n + io], "no IO->IO");
        assert!(m[cf * n + io], "IO->Cf");
        assert!(m[io * n + cf], "Cf->IO");
        assert!(!m[cs * n + io], "no IO->Cs");
        assert!(!m[io * n + cs], "no Cs->IO");
        assert!(m[cs * n + cs] && m[cf * n + cs] && m[cs * n + cf]);
    }

    #[test]
    fn bad_configs_are_named() {
        let mut c = MtrnnConfig::default();
        c.groups[1].tau = 0.5;
        assert!(c.validate().unwrap_err().to_string().contains("Cf"));
        let mut c = MtrnnConfig::default();
        c.connections.push(Connection::new("Cx", "IO"));
        assert!(c.validate().unwrap_err().to_string().contains("Cx"));
        let c = MtrnnConfig::default().with_io_channels(vec![ChannelGroup::new("a", 3)]);
        assert!(c.validate().unwrap_err().to_string().contains("27"));
        let c = MtrnnConfig::default().with_learnable_init(&["IO"]);
        assert!(c.validate().is_err());
    }
}
