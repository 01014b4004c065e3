//! The verification prompt, after the paper's template (its appendix figure "Prompt template
//! for candidate action scoring"), as segments the model fills with scene tokens, action
//! tokens and, in `generate` mode, the reasoning it writes.
//!
//! In the paper's order the candidate action comes right after the instruction, so only the
//! scene and the instruction are shared by the `k` candidates. [`Layout::SharedReasoning`]
//! goes further: everything candidate-independent moves before the action, into the shared
//! prefix: the evaluation prompt with its three steps and the reasoning about grounding (step
//! 1) and the spatial relations of the current and goal states (step 2). Per candidate remain
//! the action, the score question and, in `generate` mode, the step-3 reasoning about that
//! action.

use serde::{Deserialize, Serialize};

/// How the spatially-grounded action reasoning (SGAR) takes part.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Reasoning {
    /// Direct score: no reasoning prompt.
    Off,
    /// The step prompts are in the sequence; nothing is generated.
    Prompted,
    /// The model writes its chain of thought (greedy, up to a budget) before the score.
    Generate,
}

/// Where the reasoning sits relative to the candidate action.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Layout {
    /// The paper's order: action, then all three reasoning steps.
    Paper,
    /// Steps 1 and 2 before the action, in the shared prefix; step 3 after it.
    SharedReasoning,
}

/// One piece of the token sequence.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Segment {
    Text(String),
    /// The scene tokens: geometry tokens, then the aggregated visual tokens.
    Scene,
    /// The candidate's seven action tokens.
    Action,
    /// Where the model's reasoning goes: generated in `generate` mode, the annotation when
    /// training with the reasoning loss.
    Reasoning,
}

/// The prompt for one instruction, split into the part every candidate shares and the part
/// that follows the candidate's action tokens.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Prompt {
    /// Scene, instruction and (with [`Layout::SharedReasoning`]) the shared reasoning; ends
    /// right before the action tokens.
    pub prefix: Vec<Segment>,
    /// Starts with [`Segment::Action`]; ends at the score position.
    pub candidate: Vec<Segment>,
}

const OBSERVATION: &str =
    " shows the current observation from the robot's third-person camera.\n\n";
const STEP_1: &str = "Step 1: Task-relevant object grounding.\n\nIdentify whether the target object for the task is visible in the scene and describe its approximate location.\n\n";
const STEP_2: &str = "Step 2: Spatial reasoning and goal-progress assessment.\n\nUsing the image and depth information, describe the relative positional relationship between the task-related objects in the current state and the goal state.\n\n";
const STEP_3: &str = "Step 3: Verification score estimation.\n\nBased on the above reasoning, evaluate the quality of the robot action. You should also consider the following factors: task success, spatial relationship between the objects and the robot, collision risk, human preferences, and contribution to task completion.\n\n";
const EVALUATE: &str = "USER: Please evaluate the quality of the robot action.\n\nBefore evaluating the action, explicitly reason about the spatial situation and the contribution to task completion in the following steps:\n\n";
const FINAL: &str = "\n\nUSER: Please output the final quality score the robot action.\n\nASSISTANT: The quality score of the robot action is";
const SHARED_QUESTION: &str = "\n\nUSER: What action should the robot take to effectively accomplish the task? Then output the final quality score of that robot action.\n\nASSISTANT: The robot may take the action ";
const SCORE: &str = " The quality score of the robot action is";

/// Builds the prompt for `instruction` (lower-cased and stripped of a final full stop, as it
/// follows "attempting to").
pub fn build(instruction: &str, reasoning: Reasoning, layout: Layout) -> Prompt {
    let task = instruction.trim().trim_end_matches('.').to_lowercase();
    let ask = format!(
        "The robot manipulation arm is attempting to {task}. What action should the robot take to effectively accomplish the task?\n\nASSISTANT: The robot may take the action "
    );
    let mut prefix = vec![
        Segment::Text("USER: ".into()),
        Segment::Scene,
        Segment::Text(OBSERVATION.into()),
    ];
    let mut candidate = vec![Segment::Action];
    let evaluate = |out: &mut Vec<Segment>| {
        out.push(Segment::Text(format!(
            "{EVALUATE}{STEP_1}{STEP_2}{STEP_3}ASSISTANT:"
        )));
        if reasoning == Reasoning::Generate {
            out.push(Segment::Reasoning);
        }
    };
    match (reasoning, layout) {
        (Reasoning::Off, _) => {
            prefix.push(Segment::Text(ask));
            candidate.push(Segment::Text(format!(" in the next step.{FINAL}")));
        }
        (_, Layout::Paper) => {
            prefix.push(Segment::Text(ask));
            candidate.push(Segment::Text(" in the next step.\n\n".into()));
            evaluate(&mut candidate);
            candidate.push(Segment::Text(FINAL.into()));
        }
        (_, Layout::SharedReasoning) => {
            // Everything that does not depend on the candidate comes first: the evaluation
            // prompt with all three steps, the reasoning about grounding and the current and
            // goal states, and the score question. Per candidate remain its action tokens,
            // its step-3 reasoning in `generate` mode, and the score position.
            prefix.push(Segment::Text(format!(
                "The robot manipulation arm is attempting to {task}.\n\n"
            )));
            evaluate(&mut prefix);
            prefix.push(Segment::Text(SHARED_QUESTION.into()));
            candidate.push(Segment::Text(" in the next step.".into()));
            if reasoning == Reasoning::Generate {
                candidate.push(Segment::Text(" Step 3:".into()));
                candidate.push(Segment::Reasoning);
            }
            candidate.push(Segment::Text(SCORE.into()));
        }
    }
    merge_text(&mut prefix);
    merge_text(&mut candidate);
    Prompt { prefix, candidate }
}

/// The reasoning annotations of one training example, as the text the model learns to write.
///
/// Training attaches them as continuations that branch off the scoring sequence: the shared
/// steps 1 and 2 continue the shared prefix, and a candidate's step 3 continues that
/// candidate's sequence after its score position. The score itself never reads the text, so
/// inference in `prompted` mode needs neither the privileged annotations nor any generation on
/// the critical path, while the reasoning cross-entropy still shapes the hidden states that
/// score (the same positions must predict the grounding, the relations and the action's
/// effect).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ReasoningTargets {
    /// Steps 1 and 2, after the shared prefix.
    pub shared: String,
    /// `(candidate index, step 3)` for the candidates whose step 3 is trained; any subset.
    pub per_candidate: Vec<(usize, String)>,
}

impl ReasoningTargets {
    /// The targets for one observation's `grounding` and `relations` and the `effect`s of some
    /// of its candidates, `(candidate index, effect)`.
    pub fn new(
        grounding: &str,
        relations: &str,
        effects: impl IntoIterator<Item = (usize, String)>,
    ) -> Self {
        ReasoningTargets {
            shared: format!(" Step 1: {grounding}\nStep 2: {relations}"),
            per_candidate: effects
                .into_iter()
                .map(|(i, e)| (i, format!(" Step 3: {e}")))
                .collect(),
        }
    }
}

fn merge_text(segments: &mut Vec<Segment>) {
    let mut out: Vec<Segment> = Vec::with_capacity(segments.len());
    for s in segments.drain(..) {
        match (out.last_mut(), s) {
            (Some(Segment::Text(a)), Segment::Text(b)) => a.push_str(&b),
            (_, s) => out.push(s),
        }
    }
    *segments = out;
}

#[cfg(test)]
mod tests {
    use super::*;

    fn text(segments: &[Segment]) -> String {
        segments
            .iter()
            .map(|s| match s {
                Segment::Text(t) => t.clone(),
                Segment::Scene => "<img>".into(),
                Segment::Action => "<action_holder>".into(),
                Segment::Reasoning => "<reasoning>".into(),
            })
            .collect()
    }

    #[test]
    fn the_paper_layout_reproduces_the_template() {
        let p = build("Put carrot on plate.", Reasoning::Prompted, Layout::Paper);
        let whole = text(&p.prefix) + &text(&p.candidate);
        let expected = "USER: <img> shows the current observation from the robot's third-person camera.\n\n\
The robot manipulation arm is attempting to put carrot on plate. What action should the robot take to effectively accomplish the task?\n\n\
ASSISTANT: The robot may take the action <action_holder> in the next step.\n\n\
USER: Please evaluate the quality of the robot action.\n\n\
Before evaluating the action, explicitly reason about the spatial situation and the contribution to task completion in the following steps:\n\n\
Step 1: Task-relevant object grounding.\n\n\
Identify whether the target object for the task is visible in the scene and describe its approximate location.\n\n\
Step 2: Spatial reasoning and goal-progress assessment.\n\n\
Using the image and depth information, describe the relative positional relationship between the task-related objects in the current state and the goal state.\n\n\
Step 3: Verification score estimation.\n\n\
Based on the above reasoning, evaluate the quality of the robot action. You should also consider the following factors: task success, spatial relationship between the objects and the robot, collision risk, human preferences, and contribution to task completion.\n\n\
ASSISTANT:\n\n\
USER: Please output the final quality score the robot action.\n\n\
ASSISTANT: The quality score of the robot action is";
        assert_eq!(whole, expected);
        assert_eq!(
            p.candidate[0],
            Segment::Action,
            "the prefix ends right before the action"
        );
        assert!(!p.prefix.contains(&Segment::Action));
    }

    #[test]
    fn modes_and_layouts_place_reasoning_where_documented() {
        let off = build(
            "stack the green block on the yellow block",
            Reasoning::Off,
            Layout::Paper,
        );
        assert!(!text(&off.candidate).contains("Step"));
        assert!(text(&off.candidate).ends_with("The quality score of the robot action is"));

        let gen = build(
            "put the spoon on the towel",
            Reasoning::Generate,
            Layout::Paper,
        );
        assert_eq!(
            gen.candidate
                .iter()
                .filter(|s| **s == Segment::Reasoning)
                .count(),
            1
        );
        assert!(!gen.prefix.contains(&Segment::Reasoning));

        let shared = build(
            "put the spoon on the towel",
            Reasoning::Generate,
            Layout::SharedReasoning,
        );
        let (pre, cand) = (text(&shared.prefix), text(&shared.candidate));
        assert!(
            pre.contains("Step 1:")
                && pre.contains("Step 2:")
                && pre.contains("Step 3: Verification")
        );
        assert!(!cand.contains("Step 1") && !cand.contains("Verification score estimation"));
        let prompted = build(
            "put the spoon on the towel",
            Reasoning::Prompted,
            Layout::SharedReasoning,
        );
        assert_eq!(
            prompted.candidate.len(),
            2,
            "action, then the score question: {:?}",
            prompted.candidate
        );
        assert_eq!(
            shared
                .prefix
                .iter()
                .filter(|s| **s == Segment::Reasoning)
                .count(),
            1,
            "shared reasoning is generated once"
        );
        assert_eq!(
            shared
                .candidate
                .iter()
                .filter(|s| **s == Segment::Reasoning)
                .count(),
            1
        );
        assert_eq!(shared.candidate[0], Segment::Action);
    }
}
