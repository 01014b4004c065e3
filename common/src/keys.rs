//! Every zenoh key expression VeriSpace uses. Nothing outside this module formats a key.
//!
//! Ids placed in keys are checked by [`crate::validate::check_id`], so they never contain the
//! characters zenoh gives meaning to.

const ROOT: &str = "verispace";

/// Robot -> fabric: a robot's observations.
pub fn observation(robot: &str) -> String {
    format!("{ROOT}/robot/{robot}/observation")
}
/// Matches every robot's observations.
pub const ALL_OBSERVATIONS: &str = "verispace/robot/*/observation";

/// Fabric -> robot: the action to execute.
pub fn action(robot: &str) -> String {
    format!("{ROOT}/robot/{robot}/action")
}

/// Fabric -> robot: the decision record of each step.
pub fn decision(robot: &str) -> String {
    format!("{ROOT}/robot/{robot}/decision")
}

/// Fabric -> robot: why an observation was refused.
pub fn rejected(robot: &str) -> String {
    format!("{ROOT}/robot/{robot}/rejected")
}

/// The robot id in a key of the form `verispace/robot/{robot}/...`.
pub fn robot_of(key: &str) -> Option<&str> {
    chunk_after(key, &[ROOT, "robot"])
}

/// Sampler -> replicas: the candidate sets a coordinator asked to be published, for one robot
/// (internal bincode, not part of the robot-facing protocol).
pub fn candidates(robot: &str) -> String {
    format!("{ROOT}/candidates/{robot}")
}
/// Matches every robot's candidate sets.
pub const ALL_CANDIDATES: &str = "verispace/candidates/*";

/// A sampler's queryable.
pub fn sampler(sampler: &str) -> String {
    format!("{ROOT}/sampler/{sampler}/sample")
}

/// A replica's scoring queryable.
pub fn score(replica: &str) -> String {
    format!("{ROOT}/verifier/{replica}/score")
}

/// Liveliness token of a verifier replica.
pub fn replica_alive(replica: &str) -> String {
    format!("{ROOT}/alive/verifier/{replica}")
}
/// Matches every replica's liveliness token.
pub const ALL_REPLICAS_ALIVE: &str = "verispace/alive/verifier/*";

/// Liveliness token of a sampler.
pub fn sampler_alive(sampler: &str) -> String {
    format!("{ROOT}/alive/sampler/{sampler}")
}
/// Matches every sampler's liveliness token.
pub const ALL_SAMPLERS_ALIVE: &str = "verispace/alive/sampler/*";

/// The id in a liveliness key `verispace/alive/{kind}/{id}`.
pub fn id_of_alive(key: &str) -> Option<&str> {
    let rest = key.strip_prefix("verispace/alive/")?;
    let (_, id) = rest.split_once('/')?;
    (!id.is_empty() && !id.contains('/')).then_some(id)
}

/// The coordinator's store of recent observations, for replicas and samplers that missed the
/// robot's publication.
pub fn stored_observation(robot: &str, step: u64) -> String {
    format!("{ROOT}/store/{robot}/{step}")
}
/// Matches every stored observation.
pub const ALL_STORED_OBSERVATIONS: &str = "verispace/store/*/*";

/// `(robot, step)` of a [`stored_observation`] key.
pub fn parse_stored_observation(key: &str) -> Option<(&str, u64)> {
    let rest = key.strip_prefix("verispace/store/")?;
    let (robot, step) = rest.split_once('/')?;
    Some((robot, step.parse().ok()?))
}

fn chunk_after<'a>(key: &'a str, prefix: &[&str]) -> Option<&'a str> {
    let mut parts = key.split('/');
    for p in prefix {
        if parts.next()? != *p {
            return None;
        }
    }
    parts.next().filter(|c| !c.is_empty())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_round_trip_their_ids() {
        assert_eq!(robot_of(&observation("arm-1")), Some("arm-1"));
        assert_eq!(robot_of(&action("arm-1")), Some("arm-1"));
        assert_eq!(robot_of("verispace/sampler/x/sample"), None);
        assert_eq!(id_of_alive(&replica_alive("r3")), Some("r3"));
        assert_eq!(id_of_alive(&sampler_alive("s")), Some("s"));
        assert_eq!(
            parse_stored_observation(&stored_observation("arm", 42)),
            Some(("arm", 42))
        );
        assert_eq!(parse_stored_observation("verispace/store/arm/x"), None);
    }
}
