//! Named channel groups of a sequence's rows.

use std::ops::Range;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// A named, contiguous group of channels, e.g. `joints` (12 wide).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ChannelGroup {
    /// Group name, unique within a layout.
    pub name: String,
    /// Number of channels (at least 1).
    pub width: usize,
    /// Optional per-channel labels (empty, or exactly `width` of them).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub labels: Vec<String>,
}

impl ChannelGroup {
    /// An unlabelled group.
    pub fn new(name: impl Into<String>, width: usize) -> Self {
        ChannelGroup {
            name: name.into(),
            width,
            labels: Vec::new(),
        }
    }

    /// A group whose width is the number of labels.
    pub fn labelled<I, S>(name: impl Into<String>, labels: I) -> Self
    where
        I: IntoIterator<Item = S>,
        S: Into<String>,
    {
        let labels: Vec<String> = labels.into_iter().map(Into::into).collect();
        ChannelGroup {
            name: name.into(),
            width: labels.len(),
            labels,
        }
    }

    /// The label of channel `k` of the group: its own label if it has one,
    /// else `k` as text.
    pub fn channel_label(&self, k: usize) -> String {
        self.labels.get(k).cloned().unwrap_or_else(|| k.to_string())
    }
}

/// The ordered channel groups that make up one row (time step) of a
/// sequence. Lookups by group name give channel ranges.
///
/// Serialises as a JSON list of groups and validates when deserialised.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "Vec<ChannelGroup>", into = "Vec<ChannelGroup>")]
pub struct ChannelLayout {
    groups: Vec<ChannelGroup>,
    offsets: Vec<usize>,
    width: usize,
}

impl ChannelLayout {
    /// Name of the joint-angle group in the default layout.
    pub const JOINTS: &'static str = "joints";
    /// Name of the gripper group in the default layout.
    pub const GRIPPERS: &'static str = "grippers";
    /// Name of the image-feature group in the default layout.
    pub const IMAGE: &'static str = "image";
    /// Name of the instruction group in the default layout.
    pub const INSTRUCTION: &'static str = "instruction";

    /// A layout from groups in row order.
    ///
    /// # Errors
    /// [`Error::Invalid`] for no groups, a blank name, a zero width or a
    /// label count that differs from the width; [`Error::DuplicateName`] for
    /// a repeated group name.
    pub fn new(groups: Vec<ChannelGroup>) -> Result<Self> {
        if groups.is_empty() {
            return Err(Error::invalid(
                "channel layout",
                "it needs at least one group",
            ));
        }
        let mut offsets = Vec::with_capacity(groups.len());
        let mut width = 0usize;
        for (i, g) in groups.iter().enumerate() {
            if g.name.trim().is_empty() {
                return Err(Error::invalid(
                    "channel layout",
                    format!("group {i} has a blank name"),
                ));
            }
            if groups[..i].iter().any(|o| o.name == g.name) {
                return Err(Error::DuplicateName {
                    kind: "channel group",
                    name: g.name.clone(),
                });
            }
            if g.width == 0 {
                return Err(Error::invalid(
                    "channel layout",
                    format!("group '{}' has width 0", g.name),
                ));
            }
            if !g.labels.is_empty() && g.labels.len() != g.width {
                return Err(Error::invalid(
                    "channel layout",
                    format!(
                        "group '{}' has width {} but {} labels",
                        g.name,
                        g.width,
                        g.labels.len()
                    ),
                ));
            }
            offsets.push(width);
            width += g.width;
        }
        Ok(ChannelLayout {
            groups,
            offsets,
            width,
        })
    }

    /// The default 27-channel Nextage layout: `joints` 12 (`RARM_JOINT0-5`,
    /// `LARM_JOINT0-5`), `grippers` 2 (`RARM_GRIPPER`, `LARM_GRIPPER`),
    /// `image` 10 (`f0-f9`) and `instruction` 3 (`Right`, `Left`, `Up`).
    pub fn nextage() -> Self {
        let joints = (0..6)
            .map(|i| format!("RARM_JOINT{i}"))
            .chain((0..6).map(|i| format!("LARM_JOINT{i}")));
        ChannelLayout::new(vec![
            ChannelGroup::labelled(Self::JOINTS, joints),
            ChannelGroup::labelled(Self::GRIPPERS, ["RARM_GRIPPER", "LARM_GRIPPER"]),
            ChannelGroup::labelled(Self::IMAGE, (0..10).map(|i| format!("f{i}"))),
            ChannelGroup::labelled(Self::INSTRUCTION, ["Right", "Left", "Up"]),
        ])
        .expect("the default layout is valid")
    }

    /// A layout of one unlabelled group.
    ///
    /// # Errors
    /// As [`ChannelLayout::new`].
    pub fn single(name: impl Into<String>, width: usize) -> Result<Self> {
        ChannelLayout::new(vec![ChannelGroup::new(name, width)])
    }

    /// Total number of channels.
    pub fn width(&self) -> usize {
        self.width
    }

    /// The groups in row order.
    pub fn groups(&self) -> &[ChannelGroup] {
        &self.groups
    }

    /// Group names in row order.
    pub fn group_names(&self) -> Vec<String> {
        self.groups.iter().map(|g| g.name.clone()).collect()
    }

    /// Whether a group called `name` exists.
    pub fn contains(&self, name: &str) -> bool {
        self.groups.iter().any(|g| g.name == name)
    }

    fn position(&self, name: &str) -> Result<usize> {
        self.groups
            .iter()
            .position(|g| g.name == name)
            .ok_or_else(|| Error::UnknownGroup {
                group: name.to_string(),
                known: self.group_names(),
            })
    }

    /// The group called `name`.
    ///
    /// # Errors
    /// [`Error::UnknownGroup`] when absent.
    pub fn group(&self, name: &str) -> Result<&ChannelGroup> {
        Ok(&self.groups[self.position(name)?])
    }

    /// The channel range of the group called `name`.
    ///
    /// # Errors
    /// [`Error::UnknownGroup`] when absent.
    pub fn range(&self, name: &str) -> Result<Range<usize>> {
        let i = self.position(name)?;
        Ok(self.offsets[i]..self.offsets[i] + self.groups[i].width)
    }

    /// Label of channel `channel`, as `group/label` (or `group/k` for
    /// unlabelled groups); `None` past the last channel.
    pub fn label(&self, channel: usize) -> Option<String> {
        if channel >= self.width {
            return None;
        }
        let i = self.offsets.partition_point(|&o| o <= channel) - 1;
        let g = &self.groups[i];
        Some(format!(
            "{}/{}",
            g.name,
            g.channel_label(channel - self.offsets[i])
        ))
    }

    /// All channel labels in order (see [`ChannelLayout::label`]).
    pub fn labels(&self) -> Vec<String> {
        (0..self.width).filter_map(|c| self.label(c)).collect()
    }

    /// The channel whose label is `label`, given either as `group/label` or
    /// as a bare label such as `LARM_JOINT0` (first match).
    pub fn find_label(&self, label: &str) -> Option<usize> {
        for (i, g) in self.groups.iter().enumerate() {
            for k in 0..g.width {
                let own = g.channel_label(k);
                if own == label || format!("{}/{own}", g.name) == label {
                    return Some(self.offsets[i] + k);
                }
            }
        }
        None
    }

    /// The same layout without the named groups.
    ///
    /// # Errors
    /// [`Error::UnknownGroup`] for a name that is not in the layout;
    /// [`Error::Invalid`] when nothing would be left.
    pub fn without(&self, names: &[&str]) -> Result<Self> {
        for n in names {
            self.position(n)?;
        }
        ChannelLayout::new(
            self.groups
                .iter()
                .filter(|g| !names.contains(&g.name.as_str()))
                .cloned()
                .collect(),
        )
    }

    /// Only the named groups, in the order given.
    ///
    /// # Errors
    /// [`Error::UnknownGroup`] for a name that is not in the layout;
    /// [`Error::DuplicateName`] when a name repeats; [`Error::Invalid`] for
    /// an empty list.
    pub fn select(&self, names: &[&str]) -> Result<Self> {
        let groups = names
            .iter()
            .map(|n| self.group(n).cloned())
            .collect::<Result<Vec<_>>>()?;
        ChannelLayout::new(groups)
    }

    /// The same layout with `group` inserted before group position `at`
    /// (`at == groups().len()` appends).
    ///
    /// # Errors
    /// [`Error::Invalid`] when `at` is past the end; as
    /// [`ChannelLayout::new`] otherwise.
    pub fn with_group_at(&self, at: usize, group: ChannelGroup) -> Result<Self> {
        if at > self.groups.len() {
            return Err(Error::invalid(
                "channel layout",
                format!(
                    "cannot insert a group at position {at} of {}",
                    self.groups.len()
                ),
            ));
        }
        let mut groups = self.groups.clone();
        groups.insert(at, group);
        ChannelLayout::new(groups)
    }
}

impl Default for ChannelLayout {
    fn default() -> Self {
        ChannelLayout::nextage()
    }
}

impl TryFrom<Vec<ChannelGroup>> for ChannelLayout {
    type Error = Error;
    fn try_from(groups: Vec<ChannelGroup>) -> Result<Self> {
        ChannelLayout::new(groups)
    }
}

impl From<ChannelLayout> for Vec<ChannelGroup> {
    fn from(l: ChannelLayout) -> Self {
        l.groups
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_layout() {
        let l = ChannelLayout::nextage();
        assert_eq!(l.width(), 27);
        assert_eq!(l.range("joints").unwrap(), 0..12);
        assert_eq!(l.range("grippers").unwrap(), 12..14);
        assert_eq!(l.range("image").unwrap(), 14..24);
        assert_eq!(l.range("instruction").unwrap(), 24..27);
        assert_eq!(l.label(6).unwrap(), "joints/LARM_JOINT0");
        assert_eq!(l.label(26).unwrap(), "instruction/Up");
        assert_eq!(l.label(27), None);
        assert_eq!(l.find_label("LARM_JOINT0"), Some(6));
        assert_eq!(l.find_label("grippers/LARM_GRIPPER"), Some(13));
        assert_eq!(l.find_label("nope"), None);
        assert!(matches!(l.range("camera"), Err(Error::UnknownGroup { .. })));
        assert_eq!(l.labels().len(), 27);
    }

    #[test]
    fn edits_and_validation() {
        let l = ChannelLayout::nextage();
        let raw = l.without(&["image"]).unwrap();
        assert_eq!(raw.width(), 17);
        assert_eq!(raw.range("instruction").unwrap(), 14..17);
        let back = raw
            .with_group_at(2, l.group("image").unwrap().clone())
            .unwrap();
        assert_eq!(back, l);
        assert!(raw.with_group_at(9, ChannelGroup::new("x", 1)).is_err());
        assert!(l.without(&["camera"]).is_err());
        let sel = l.select(&["grippers", "joints"]).unwrap();
        assert_eq!(sel.range("joints").unwrap(), 2..14);
        assert!(ChannelLayout::new(vec![]).is_err());
        assert!(ChannelLayout::single("x", 0).is_err());
        assert!(
            ChannelLayout::new(vec![ChannelGroup::new("a", 1), ChannelGroup::new("a", 2)]).is_err()
        );
        let mut g = ChannelGroup::labelled("a", ["x", "y"]);
        g.width = 3;
        assert!(ChannelLayout::new(vec![g]).is_err());
        let other = ChannelLayout::single("torques", 7).unwrap();
        assert_eq!(other.label(3).unwrap(), "torques/3");
        let json = serde_json::to_string(&l).unwrap();
        assert_eq!(serde_json::from_str::<ChannelLayout>(&json).unwrap(), l);
        assert!(serde_json::from_str::<ChannelLayout>("[]").is_err());
    }
}
