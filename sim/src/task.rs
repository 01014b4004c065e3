//! The four SimplerEnv-WidowX tasks and the out-of-distribution variants.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::objects::{self, ObjectSpec};

/// One of the four tasks, each mirroring its SimplerEnv-WidowX namesake.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Task {
    Carrot,
    Eggplant,
    Stack,
    Spoon,
}

impl Task {
    pub const ALL: [Task; 4] = [Task::Carrot, Task::Eggplant, Task::Stack, Task::Spoon];

    /// The instruction, verbatim from SimplerEnv.
    pub fn instruction(self) -> &'static str {
        match self {
            Task::Carrot => "put carrot on plate",
            Task::Eggplant => "put eggplant into yellow basket",
            Task::Stack => "stack the green block on the yellow block",
            Task::Spoon => "put the spoon on the towel",
        }
    }

    /// Control steps before the episode ends (at 5 Hz).
    pub fn episode_limit(self) -> usize {
        match self {
            Task::Eggplant => 120,
            _ => 60,
        }
    }

    /// The object to move.
    pub fn source(self) -> ObjectSpec {
        match self {
            Task::Carrot => objects::carrot(),
            Task::Eggplant => objects::eggplant(),
            Task::Stack => objects::green_block(),
            Task::Spoon => objects::spoon(),
        }
    }

    /// The object to put it on.
    pub fn target(self) -> ObjectSpec {
        match self {
            Task::Carrot => objects::plate(),
            Task::Eggplant => objects::yellow_basket(),
            Task::Stack => objects::yellow_block(),
            Task::Spoon => objects::towel(),
        }
    }

    /// A short name for files, metrics and command lines.
    pub fn slug(self) -> &'static str {
        match self {
            Task::Carrot => "carrot",
            Task::Eggplant => "eggplant",
            Task::Stack => "stack",
            Task::Spoon => "spoon",
        }
    }

    /// The task whose instruction is `text`, if any.
    pub fn from_instruction(text: &str) -> Option<Task> {
        Task::ALL.into_iter().find(|t| t.instruction() == text)
    }
}

impl fmt::Display for Task {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.slug())
    }
}

impl FromStr for Task {
    type Err = String;
    fn from_str(s: &str) -> Result<Task, String> {
        Task::ALL
            .into_iter()
            .find(|t| t.slug() == s)
            .ok_or_else(|| format!("unknown task {s:?}; expected carrot, eggplant, stack or spoon"))
    }
}

/// Which out-of-distribution condition an episode runs under. None of these appear in the
/// data that `verispace collect` writes for training.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Variant {
    /// The training distribution.
    #[default]
    Nominal,
    /// The target stands on one cube.
    RaisedOne,
    /// The target stands on two stacked cubes.
    RaisedTwo,
    /// Distractors with shapes and colours never seen in training.
    UnseenObjects,
    /// The camera pose is jittered per episode and depth carries RealSense-like noise.
    SensorNoise,
}

impl Variant {
    pub const ALL: [Variant; 5] = [
        Variant::Nominal,
        Variant::RaisedOne,
        Variant::RaisedTwo,
        Variant::UnseenObjects,
        Variant::SensorNoise,
    ];

    pub fn slug(self) -> &'static str {
        match self {
            Variant::Nominal => "nominal",
            Variant::RaisedOne => "raised-one",
            Variant::RaisedTwo => "raised-two",
            Variant::UnseenObjects => "unseen-objects",
            Variant::SensorNoise => "sensor-noise",
        }
    }

    /// How many cubes the target stands on.
    pub fn pedestal_cubes(self) -> usize {
        match self {
            Variant::RaisedOne => 1,
            Variant::RaisedTwo => 2,
            _ => 0,
        }
    }
}

impl fmt::Display for Variant {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.slug())
    }
}

impl FromStr for Variant {
    type Err = String;
    fn from_str(s: &str) -> Result<Variant, String> {
        Variant::ALL
            .into_iter()
            .find(|v| v.slug() == s)
            .ok_or_else(|| {
                format!(
                    "unknown variant {s:?}; expected nominal, raised-one, raised-two, \
                     unseen-objects or sensor-noise"
                )
            })
    }
}
