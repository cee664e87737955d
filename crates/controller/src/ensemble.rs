//! An ensemble of policies that acts as one: every member gets the same
//! input and the ensemble's output is the members' mean.
//!
//! Closed-loop channels are mixed from the ensemble's own previous output
//! (the mean), not from each member's, so all members follow one
//! trajectory and a member's idiosyncratic drift is pulled back by the
//! others instead of compounding. With one member the ensemble is that
//! member, bit for bit.

use crate::error::DeviceError;
use crate::traits::Policy;

/// Several policies of one width, averaged.
#[derive(Clone, Debug)]
pub struct Ensemble<P> {
    members: Vec<P>,
    /// The last mean output; `None` before the first step.
    last: Option<Vec<f32>>,
    width: usize,
}

impl<P: Policy> Ensemble<P> {
    /// An ensemble of `members` (at least one, all of one width).
    ///
    /// # Errors
    /// When `members` is empty or their widths differ.
    pub fn new(members: Vec<P>) -> Result<Self, DeviceError> {
        let width = members
            .first()
            .ok_or_else(|| DeviceError::new("an ensemble needs at least one member"))?
            .width();
        if let Some((k, p)) = members.iter().enumerate().find(|(_, p)| p.width() != width) {
            return Err(DeviceError::new(format!(
                "ensemble member {k} has width {}, member 0 has {width}",
                p.width()
            )));
        }
        Ok(Self {
            members,
            last: None,
            width,
        })
    }

    /// The members.
    pub fn members(&self) -> &[P] {
        &self.members
    }
}

impl<P: Policy> Policy for Ensemble<P> {
    fn width(&self) -> usize {
        self.width
    }

    fn reset(&mut self) -> Result<(), DeviceError> {
        self.last = None;
        self.members.iter_mut().try_for_each(Policy::reset)
    }

    fn step(&mut self, observed: &[f32], mix: &[f32]) -> Result<Vec<f32>, DeviceError> {
        if observed.len() != self.width || mix.len() != self.width {
            return Err(DeviceError::new(format!(
                "ensemble step: {} observed values and {} mix ratios for width {}",
                observed.len(),
                mix.len(),
                self.width
            )));
        }
        // The same expression as `Mtrnn::step_mixed`, so that one member
        // gives that member's numbers exactly.
        let input: Vec<f32> = match &self.last {
            Some(y) => observed
                .iter()
                .zip(y)
                .zip(mix)
                .map(|((&o, &y), &r)| r * y + (1.0 - r) * o)
                .collect(),
            None => observed.to_vec(),
        };
        let open = vec![0.0f32; self.width];
        let mut mean = vec![0.0f32; self.width];
        for m in &mut self.members {
            let y = m.step(&input, &open)?;
            for (s, v) in mean.iter_mut().zip(&y) {
                *s += v;
            }
        }
        if self.members.len() > 1 {
            let k = self.members.len() as f32;
            mean.iter_mut().for_each(|s| *s /= k);
        }
        self.last = Some(mean.clone());
        Ok(mean)
    }

    /// `[has_last, last.., then per member: len, snapshot..]`.
    fn snapshot(&self) -> Vec<f64> {
        let mut s = Vec::new();
        match &self.last {
            Some(y) => {
                s.push(1.0);
                s.extend(y.iter().map(|&v| f64::from(v)));
            }
            None => {
                s.push(0.0);
                s.extend(std::iter::repeat_n(0.0, self.width));
            }
        }
        for m in &self.members {
            let ms = m.snapshot();
            s.push(ms.len() as f64);
            s.extend(ms);
        }
        s
    }

    fn restore(&mut self, snapshot: &[f64]) -> Result<(), DeviceError> {
        let bad = |why: &str| DeviceError::new(format!("ensemble snapshot: {why}"));
        if snapshot.len() < 1 + self.width {
            return Err(bad("too short"));
        }
        let flag = snapshot[0];
        let last = if flag == 1.0 {
            Some(
                snapshot[1..1 + self.width]
                    .iter()
                    .map(|&v| v as f32)
                    .collect::<Vec<f32>>(),
            )
        } else if flag == 0.0 {
            None
        } else {
            return Err(bad("bad flag"));
        };
        let mut at = 1 + self.width;
        let mut parts = Vec::with_capacity(self.members.len());
        for _ in &self.members {
            let n = *snapshot.get(at).ok_or_else(|| bad("too short"))?;
            if !(n >= 0.0 && n.fract() == 0.0) {
                return Err(bad("bad member length"));
            }
            let n = n as usize;
            let part = snapshot
                .get(at + 1..at + 1 + n)
                .ok_or_else(|| bad("too short"))?;
            parts.push(part);
            at += 1 + n;
        }
        if at != snapshot.len() {
            return Err(bad("too long"));
        }
        for (m, part) in self.members.iter_mut().zip(parts) {
            m.restore(part)?;
        }
        self.last = last;
        Ok(())
    }

    /// The first member's probes (the members' internal states are not
    /// comparable neuron by neuron, so they are not averaged).
    fn probes(&self) -> Vec<(String, Vec<f32>)> {
        self.members[0].probes()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A leaky integrator: y = a * y + x, per channel.
    #[derive(Clone, Debug)]
    struct Leaky {
        a: f32,
        y: Vec<f32>,
    }

    impl Policy for Leaky {
        fn width(&self) -> usize {
            self.y.len()
        }
        fn reset(&mut self) -> Result<(), DeviceError> {
            self.y.iter_mut().for_each(|v| *v = 0.0);
            Ok(())
        }
        fn step(&mut self, x: &[f32], _: &[f32]) -> Result<Vec<f32>, DeviceError> {
            for (y, x) in self.y.iter_mut().zip(x) {
                *y = self.a * *y + x;
            }
            Ok(self.y.clone())
        }
        fn snapshot(&self) -> Vec<f64> {
            self.y.iter().map(|&v| f64::from(v)).collect()
        }
        fn restore(&mut self, s: &[f64]) -> Result<(), DeviceError> {
            self.y = s.iter().map(|&v| v as f32).collect();
            Ok(())
        }
        fn probes(&self) -> Vec<(String, Vec<f32>)> {
            vec![("y".into(), self.y.clone())]
        }
    }

    fn leaky(a: f32) -> Leaky {
        Leaky { a, y: vec![0.0; 2] }
    }

    #[test]
    fn the_output_is_the_mean_and_closed_channels_feed_it_back() {
        let mut e = Ensemble::new(vec![leaky(0.0), leaky(0.5)]).unwrap();
        // t = 0: the observation alone. Members give 1 and 1.
        assert_eq!(e.step(&[1.0, 1.0], &[1.0, 0.0]).unwrap(), vec![1.0, 1.0]);
        // t = 1: channel 0 closed (input = mean 1.0), channel 1 open (2.0).
        // Member a=0: [1, 2]; member a=0.5: [1.5, 2.5]; mean [1.25, 2.25].
        assert_eq!(e.step(&[5.0, 2.0], &[1.0, 0.0]).unwrap(), vec![1.25, 2.25]);
    }

    #[test]
    fn snapshots_restore_every_member_and_the_feedback() {
        let mut e = Ensemble::new(vec![leaky(0.3), leaky(0.9)]).unwrap();
        e.step(&[1.0, 2.0], &[0.5, 0.5]).unwrap();
        let s = e.snapshot();
        let a = e.step(&[0.2, 0.1], &[0.5, 0.5]).unwrap();
        e.step(&[3.0, 3.0], &[0.5, 0.5]).unwrap();
        e.restore(&s).unwrap();
        assert_eq!(e.step(&[0.2, 0.1], &[0.5, 0.5]).unwrap(), a);
        assert!(e.restore(&s[..s.len() - 1]).is_err());
        let mut long = s.clone();
        long.push(0.0);
        assert!(e.restore(&long).is_err());
        e.reset().unwrap();
        assert_eq!(e.step(&[1.0, 1.0], &[1.0, 1.0]).unwrap(), vec![1.0, 1.0]);
    }

    #[test]
    fn one_mtrnn_member_is_that_mtrnn_bit_for_bit() {
        use crate::adapters::MtrnnPolicy;
        use mtrnn::{InitialState, Mtrnn, MtrnnConfig};
        let model =
            Mtrnn::<f32>::new(MtrnnConfig::three_level(6, 10, 4, 1.0, 5.0, 70.0), 3).unwrap();
        let policy = || MtrnnPolicy::new(model.clone(), InitialState::Learned(0)).unwrap();
        let mut single = policy();
        let mut ensemble = Ensemble::new(vec![policy()]).unwrap();
        let mix = [1.0, 0.8, 0.5, 0.2, 0.0, 1.0];
        for t in 0..30 {
            let x: Vec<f32> = (0..6)
                .map(|k| ((t * 7 + k * 3) % 11) as f32 / 11.0)
                .collect();
            assert_eq!(
                single.step(&x, &mix).unwrap(),
                ensemble.step(&x, &mix).unwrap()
            );
        }
    }

    #[test]
    fn members_must_agree_on_the_width() {
        assert!(Ensemble::<Leaky>::new(Vec::new()).is_err());
        let wide = Leaky {
            a: 0.0,
            y: vec![0.0; 3],
        };
        let e = Ensemble::new(vec![leaky(0.0), wide]).unwrap_err();
        assert!(e.0.contains("member 1"), "{}", e.0);
        let mut e = Ensemble::new(vec![leaky(0.0)]).unwrap();
        assert!(e.step(&[1.0], &[0.0, 0.0]).is_err());
    }
}
