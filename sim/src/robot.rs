//! The simulated robot as a fabric client: it speaks the robot-facing protocol of
//! `docs/protocol.md` over zenoh exactly as a real robot would, publishing each observation
//! and executing the action that comes back for it.

use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};
use tracing::{debug, info_span, Instrument};
use verispace_common::protocol::{self, ActionMsg, Rejection};
use verispace_common::{keys, Action, Limits};
use zenoh::handlers::FifoChannelHandler;
use zenoh::pubsub::Subscriber;
use zenoh::qos::CongestionControl;
use zenoh::sample::Sample;

use crate::env::Episode;
use crate::task::{Task, Variant};

/// Why a step could not be completed over the fabric.
#[derive(Debug, thiserror::Error)]
pub enum RobotError {
    #[error("zenoh: {0}")]
    Zenoh(#[from] zenoh::Error),
    #[error("no action for step {step} of robot {robot} within {timeout_ms} ms")]
    Timeout {
        robot: String,
        step: u64,
        timeout_ms: u64,
    },
    #[error("the fabric rejected step {step}: {reason}")]
    Rejected { step: u64, reason: String },
    #[error("undecodable message from the fabric: {0}")]
    Decode(String),
}

/// A robot connected to the fabric.
///
/// Its step ids keep increasing across episodes, as `docs/protocol.md` asks: the fabric's
/// observation caches key on `(robot, step)`. A new `FabricRobot` counts from 0 again, which
/// the fabric takes for a restarted robot by the later capture times.
pub struct FabricRobot {
    id: String,
    next_step: std::sync::atomic::AtomicU64,
    session: zenoh::Session,
    actions: Subscriber<FifoChannelHandler<Sample>>,
    rejections: Subscriber<FifoChannelHandler<Sample>>,
}

/// The fabric's answer to one observation, as the robot saw it.
#[derive(Clone, Debug)]
pub struct StepReply {
    pub msg: ActionMsg,
    /// From publishing the observation to receiving the action.
    pub round_trip: Duration,
}

impl StepReply {
    /// The action to execute.
    pub fn action(&self) -> Action {
        self.msg.action()
    }
}

impl FabricRobot {
    /// Subscribes to robot `id`'s actions and rejections on `session`.
    pub async fn connect(session: &zenoh::Session, id: &str) -> Result<FabricRobot, RobotError> {
        Ok(FabricRobot {
            id: id.to_string(),
            next_step: std::sync::atomic::AtomicU64::new(0),
            session: session.clone(),
            actions: session.declare_subscriber(keys::action(id)).await?,
            rejections: session.declare_subscriber(keys::rejected(id)).await?,
        })
    }

    pub fn id(&self) -> &str {
        &self.id
    }

    /// Publishes the episode's current observation and waits for the action that answers it.
    /// Messages for earlier steps (late answers to a previous episode, say) are skipped.
    pub async fn step(
        &self,
        episode: &Episode,
        timeout: Duration,
    ) -> Result<StepReply, RobotError> {
        let frame = episode.render();
        let stamp_ns = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map(|d| d.as_nanos() as u64)
            .unwrap_or(0);
        let mut obs = episode.observation(&self.id, &frame, stamp_ns);
        obs.step = self
            .next_step
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let step = obs.step;
        let started = Instant::now();
        // Zenoh's default for a put is to drop it when a transmission queue stays full for
        // longer than `wait_before_drop` (1 ms, 50 ms for a fragmented frame), which a loaded
        // host can cause; a dropped observation would stall the step until the timeout.
        self.session
            .put(keys::observation(&self.id), protocol::encode(&obs))
            .congestion_control(CongestionControl::Block)
            .await?;
        let deadline = tokio::time::Instant::now() + timeout;
        let limits = Limits::default();
        loop {
            tokio::select! {
                sample = self.actions.recv_async() => {
                    let sample = sample.map_err(|e| RobotError::Decode(e.to_string()))?;
                    let msg: ActionMsg = protocol::decode(&sample.payload().to_bytes(), &limits)
                        .map_err(|e| RobotError::Decode(e.to_string()))?;
                    if msg.step == step {
                        return Ok(StepReply { msg, round_trip: started.elapsed() });
                    }
                    debug!(robot = %self.id, got = msg.step, want = step, "skipping an action for another step");
                }
                sample = self.rejections.recv_async() => {
                    let sample = sample.map_err(|e| RobotError::Decode(e.to_string()))?;
                    let r: Rejection = protocol::decode(&sample.payload().to_bytes(), &limits)
                        .map_err(|e| RobotError::Decode(e.to_string()))?;
                    if r.step == Some(step) {
                        return Err(RobotError::Rejected { step, reason: r.message });
                    }
                }
                _ = tokio::time::sleep_until(deadline) => {
                    return Err(RobotError::Timeout {
                        robot: self.id.clone(),
                        step,
                        timeout_ms: timeout.as_millis() as u64,
                    });
                }
            }
        }
    }
}

/// What happened in one episode driven by the fabric.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EpisodeOutcome {
    pub task: Task,
    pub variant: Variant,
    pub seed: u64,
    pub success: bool,
    pub steps: usize,
    /// Steps whose action a verifier chose.
    pub verified_steps: usize,
    /// Steps that got the fallback action.
    pub fallback_steps: usize,
    /// Robot-side round trip of every step, milliseconds.
    pub step_ms: Vec<f32>,
}

/// Runs `episode` to its end with actions from the fabric.
pub async fn run_episode(
    robot: &FabricRobot,
    mut episode: Episode,
    timeout: Duration,
) -> Result<EpisodeOutcome, RobotError> {
    let span =
        info_span!("episode", robot = %robot.id(), task = %episode.task, seed = episode.seed);
    async move {
        let mut outcome = EpisodeOutcome {
            task: episode.task,
            variant: episode.variant,
            seed: episode.seed,
            success: false,
            steps: 0,
            verified_steps: 0,
            fallback_steps: 0,
            step_ms: Vec::new(),
        };
        while !episode.done() {
            let reply = robot.step(&episode, timeout).await?;
            episode.step(&reply.action());
            outcome.steps += 1;
            outcome.verified_steps += reply.msg.verified as usize;
            outcome.fallback_steps += reply.msg.flags.fallback as usize;
            outcome.step_ms.push(reply.round_trip.as_secs_f32() * 1e3);
        }
        outcome.success = episode.success();
        Ok(outcome)
    }
    .instrument(span)
    .await
}
