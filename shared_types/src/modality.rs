//! The action modalities: the paper's four groups plus optional gaze and text.

use std::fmt;
use std::str::FromStr;

/// One group of interoceptive signals; one encoder process serves one modality.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Modality {
    /// Both hands, 24 skeleton points x 3 coordinates each, relative to the carpus.
    HandPose = 0,
    /// Both tactile gloves, 32 x 32 pressure maps.
    HandForce = 1,
    /// 28 skeleton points x 3 coordinates, relative to the centre of mass.
    BodyPose = 2,
    /// Both Myo armbands, 8 EMG channels each.
    Emg = 3,
    /// Gaze position in the world frame, normalised to [0, 1].
    Gaze = 4,
    /// The activity phrase, as an index into the activity vocabulary.
    Text = 5,
}

impl Modality {
    pub const ALL: [Modality; 6] = [
        Modality::HandPose,
        Modality::HandForce,
        Modality::BodyPose,
        Modality::Emg,
        Modality::Gaze,
        Modality::Text,
    ];

    /// The paper's four sensory groups, in the order of its tables.
    pub const PAPER: [Modality; 4] =
        [Modality::HandPose, Modality::HandForce, Modality::BodyPose, Modality::Emg];

    pub fn code(self) -> u32 {
        self as u32
    }

    pub fn from_code(code: u32) -> Option<Self> {
        Self::ALL.into_iter().find(|m| m.code() == code)
    }

    pub fn name(self) -> &'static str {
        match self {
            Modality::HandPose => "hand_pose",
            Modality::HandForce => "hand_force",
            Modality::BodyPose => "body_pose",
            Modality::Emg => "emg",
            Modality::Gaze => "gaze",
            Modality::Text => "text",
        }
    }

    /// The name used in the paper's tables.
    pub fn title(self) -> &'static str {
        match self {
            Modality::HandPose => "Hand pose",
            Modality::HandForce => "Hand force",
            Modality::BodyPose => "Body pose",
            Modality::Emg => "Muscle EMG",
            Modality::Gaze => "Gaze",
            Modality::Text => "Text",
        }
    }

    /// Shape of one frame's signal.
    pub fn frame_shape(self) -> &'static [usize] {
        match self {
            Modality::HandPose => &[2, 24, 3],
            Modality::HandForce => &[2, 32, 32],
            Modality::BodyPose => &[28, 3],
            Modality::Emg => &[2, 8],
            Modality::Gaze => &[2],
            Modality::Text => &[1],
        }
    }

    /// Number of values in one frame's signal.
    pub fn frame_dim(self) -> usize {
        self.frame_shape().iter().product()
    }
}

impl fmt::Display for Modality {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Modality {
    type Err = UnknownModality;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::ALL.into_iter().find(|m| m.name() == s).ok_or_else(|| UnknownModality(s.to_string()))
    }
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown modality `{0}`; expected one of hand_pose, hand_force, body_pose, emg, gaze, text")]
pub struct UnknownModality(pub String);

/// A set of modalities, one bit per [`Modality::code`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct ModalityMask(u32);

impl ModalityMask {
    pub const EMPTY: ModalityMask = ModalityMask(0);

    pub fn from_bits(bits: u32) -> Self {
        Self(bits & ((1 << Modality::ALL.len()) - 1))
    }

    pub fn bits(self) -> u32 {
        self.0
    }

    pub fn with(self, m: Modality) -> Self {
        Self(self.0 | (1 << m.code()))
    }

    pub fn without(self, m: Modality) -> Self {
        Self(self.0 & !(1 << m.code()))
    }

    pub fn contains(self, m: Modality) -> bool {
        self.0 & (1 << m.code()) != 0
    }

    pub fn is_empty(self) -> bool {
        self.0 == 0
    }

    pub fn len(self) -> usize {
        self.0.count_ones() as usize
    }

    pub fn iter(self) -> impl Iterator<Item = Modality> {
        Modality::ALL.into_iter().filter(move |m| self.contains(*m))
    }
}

impl FromIterator<Modality> for ModalityMask {
    fn from_iter<I: IntoIterator<Item = Modality>>(iter: I) -> Self {
        iter.into_iter().fold(Self::EMPTY, Self::with)
    }
}

impl fmt::Display for ModalityMask {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.is_empty() {
            return f.write_str("none");
        }
        let names: Vec<_> = self.iter().map(Modality::name).collect();
        f.write_str(&names.join("+"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip() {
        for m in Modality::ALL {
            assert_eq!(m.name().parse::<Modality>(), Ok(m));
            assert_eq!(Modality::from_code(m.code()), Some(m));
        }
        assert!("hand".parse::<Modality>().is_err());
    }

    #[test]
    fn paper_action_size_is_2292() {
        let total: usize = Modality::PAPER.iter().map(|m| m.frame_dim()).sum();
        assert_eq!(total, 2292);
    }

    #[test]
    fn mask_set_operations() {
        let m: ModalityMask = [Modality::Emg, Modality::HandPose].into_iter().collect();
        assert!(m.contains(Modality::Emg) && !m.contains(Modality::BodyPose));
        assert_eq!(m.len(), 2);
        assert_eq!(m.without(Modality::Emg).iter().collect::<Vec<_>>(), vec![Modality::HandPose]);
        assert_eq!(m.to_string(), "hand_pose+emg");
        assert_eq!(ModalityMask::from_bits(u32::MAX).len(), Modality::ALL.len());
    }
}
