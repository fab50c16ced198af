//! The channel groups of a frame ([`ChannelGroup`]) and a client's selection of them
//! ([`ChannelSet`]).

use crate::rotation::RotationFormat;
use crate::skeleton::{NUM_BODY_JOINTS, NUM_CONTACTS, NUM_EXPRESSIONS, NUM_JOINTS};
use crate::vrm::{VRM_GROUP_COMPONENTS, VRM_GROUP_ITEMS};

/// One group of output channels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum ChannelGroup {
    /// Rotations of joints 0–24 (root, body, jaw, eyes).
    Body,
    /// Rotations of joints 25–54 (fingers).
    Hands,
    /// The 100 expression coefficients.
    Face,
    /// Root translation, metres.
    Trans,
    /// The 4 foot-contact probabilities.
    Contacts,
    /// Positions of the 55 joints, metres.
    JointPositions,
    /// VRM 1.0 humanoid: 55 bone quaternions, hips translation, expression weights
    /// (see [`crate::vrm`]).
    Vrm,
}

impl ChannelGroup {
    /// Every group, in wire order.
    pub const ALL: [ChannelGroup; 7] = [
        ChannelGroup::Body,
        ChannelGroup::Hands,
        ChannelGroup::Face,
        ChannelGroup::Trans,
        ChannelGroup::Contacts,
        ChannelGroup::JointPositions,
        ChannelGroup::Vrm,
    ];

    /// The wire name (also the `start` flag and the JSON frame key).
    pub const fn name(self) -> &'static str {
        match self {
            ChannelGroup::Body => "body",
            ChannelGroup::Hands => "hands",
            ChannelGroup::Face => "face",
            ChannelGroup::Trans => "trans",
            ChannelGroup::Contacts => "contacts",
            ChannelGroup::JointPositions => "joint_positions",
            ChannelGroup::Vrm => "vrm",
        }
    }

    /// The group with this wire name.
    pub fn from_name(name: &str) -> Option<Self> {
        ChannelGroup::ALL.into_iter().find(|g| g.name() == name)
    }

    /// Its bit in the binary frame flags.
    pub const fn bit(self) -> u16 {
        1 << (self as u16)
    }

    /// Number of items (joints, coefficients, vectors) in the group.
    pub const fn items(self) -> usize {
        match self {
            ChannelGroup::Body => NUM_BODY_JOINTS,
            ChannelGroup::Hands => NUM_JOINTS - NUM_BODY_JOINTS,
            ChannelGroup::Face => NUM_EXPRESSIONS,
            ChannelGroup::Trans => 1,
            ChannelGroup::Contacts => NUM_CONTACTS,
            ChannelGroup::JointPositions => NUM_JOINTS,
            ChannelGroup::Vrm => VRM_GROUP_ITEMS,
        }
    }

    /// Floats per item under `rotation`.
    pub const fn components(self, rotation: RotationFormat) -> usize {
        match self {
            ChannelGroup::Body | ChannelGroup::Hands => rotation.components(),
            ChannelGroup::Face | ChannelGroup::Contacts => 1,
            ChannelGroup::Trans | ChannelGroup::JointPositions => 3,
            ChannelGroup::Vrm => VRM_GROUP_COMPONENTS,
        }
    }

    /// Floats of the group per frame under `rotation`.
    pub const fn len(self, rotation: RotationFormat) -> usize {
        self.items() * self.components(rotation)
    }

    /// Index of the first SMPL-X joint the group covers, for joint groups.
    pub const fn first_joint(self) -> Option<usize> {
        match self {
            ChannelGroup::Body | ChannelGroup::JointPositions => Some(0),
            ChannelGroup::Hands => Some(NUM_BODY_JOINTS),
            ChannelGroup::Face
            | ChannelGroup::Trans
            | ChannelGroup::Contacts
            | ChannelGroup::Vrm => None,
        }
    }
}

/// Which channel groups a client receives (`start.body`, `start.hands`, ...).
///
/// The default is `body`, `hands`, `face` and `trans` on, `contacts`,
/// `joint_positions` and `vrm` off.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ChannelSet {
    /// Joints 0–24 rotations. Default on.
    pub body: bool,
    /// Joints 25–54 rotations. Default on.
    pub hands: bool,
    /// Expression coefficients. Default on.
    pub face: bool,
    /// Root translation. Default on.
    pub trans: bool,
    /// Foot contacts. Default off.
    pub contacts: bool,
    /// Joint positions. Default off.
    pub joint_positions: bool,
    /// VRM humanoid output. Default off.
    pub vrm: bool,
}

impl Default for ChannelSet {
    fn default() -> Self {
        ChannelSet {
            body: true,
            hands: true,
            face: true,
            trans: true,
            contacts: false,
            joint_positions: false,
            vrm: false,
        }
    }
}

impl ChannelSet {
    /// No group.
    pub const NONE: ChannelSet = ChannelSet {
        body: false,
        hands: false,
        face: false,
        trans: false,
        contacts: false,
        joint_positions: false,
        vrm: false,
    };

    /// Every group.
    pub const ALL: ChannelSet = ChannelSet {
        body: true,
        hands: true,
        face: true,
        trans: true,
        contacts: true,
        joint_positions: true,
        vrm: true,
    };

    /// Whether `group` is selected.
    pub const fn contains(&self, group: ChannelGroup) -> bool {
        match group {
            ChannelGroup::Body => self.body,
            ChannelGroup::Hands => self.hands,
            ChannelGroup::Face => self.face,
            ChannelGroup::Trans => self.trans,
            ChannelGroup::Contacts => self.contacts,
            ChannelGroup::JointPositions => self.joint_positions,
            ChannelGroup::Vrm => self.vrm,
        }
    }

    /// Selects or deselects `group`.
    pub fn set(&mut self, group: ChannelGroup, on: bool) {
        let slot = match group {
            ChannelGroup::Body => &mut self.body,
            ChannelGroup::Hands => &mut self.hands,
            ChannelGroup::Face => &mut self.face,
            ChannelGroup::Trans => &mut self.trans,
            ChannelGroup::Contacts => &mut self.contacts,
            ChannelGroup::JointPositions => &mut self.joint_positions,
            ChannelGroup::Vrm => &mut self.vrm,
        };
        *slot = on;
    }

    /// This set with `group` selected or deselected.
    pub fn with(mut self, group: ChannelGroup, on: bool) -> Self {
        self.set(group, on);
        self
    }

    /// The selected groups, in wire order.
    pub fn groups(self) -> impl Iterator<Item = ChannelGroup> {
        ChannelGroup::ALL
            .into_iter()
            .filter(move |g| self.contains(*g))
    }

    /// Whether no group is selected.
    pub fn is_empty(&self) -> bool {
        self.groups().next().is_none()
    }

    /// The group bits of the binary frame flags.
    pub fn bits(&self) -> u16 {
        self.groups().fold(0, |acc, g| acc | g.bit())
    }

    /// The set encoded by the group bits `bits` (other bits are ignored).
    pub fn from_bits(bits: u16) -> Self {
        let mut set = ChannelSet::NONE;
        for g in ChannelGroup::ALL {
            set.set(g, bits & g.bit() != 0);
        }
        set
    }
}
