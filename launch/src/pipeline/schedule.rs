//! The swaps and kills a run was told to make at given ticks (`--swap-at
//! STAGE@TICK`, `--kill-at STAGE@TICK`): each comes due once, the first time
//! the flight has reached its tick, so a tick the launcher did not see (it
//! wakes every few ticks) still triggers it.

/// A swap or kill that has come due.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Due {
    /// The stage to swap or kill.
    pub stage: String,
    /// The tick it was scheduled at.
    pub at: u64,
}

/// The swaps and kills still to come, each in the order given.
#[derive(Clone, Debug, Default)]
pub struct Schedule {
    swaps: Vec<(String, u64)>,
    kills: Vec<(String, u64)>,
}

impl Schedule {
    /// The schedule of `--swap-at` and `--kill-at` (STAGE, TICK) pairs.
    pub fn new(swaps: &[(String, u64)], kills: &[(String, u64)]) -> Self {
        Self {
            swaps: swaps.to_vec(),
            kills: kills.to_vec(),
        }
    }

    /// The swaps due now the flight is at `tick`, removed from the schedule.
    pub fn due_swaps(&mut self, tick: u64) -> Vec<Due> {
        take_due(&mut self.swaps, tick)
    }

    /// The kills due now the flight is at `tick`, removed from the schedule.
    pub fn due_kills(&mut self, tick: u64) -> Vec<Due> {
        take_due(&mut self.kills, tick)
    }
}

/// Refuses a `--swap-at NAME@T` or `--kill-at NAME@T` among `swaps` and
/// `kills` for a bridge `name` the run does not start; the message names the
/// flag and says how to start the bridge (`how`).
pub fn refuse_for_absent_bridge(
    swaps: &[(String, u64)],
    kills: &[(String, u64)],
    name: &str,
    what: &str,
    how: &str,
) -> anyhow::Result<()> {
    let flag = swaps
        .iter()
        .map(|a| ("--swap-at", a))
        .chain(kills.iter().map(|a| ("--kill-at", a)))
        .find(|(_, (stage, _))| stage == name);
    match flag {
        Some((flag, (_, tick))) => anyhow::bail!("{flag} {name}@{tick}: no {what} runs ({how})"),
        None => Ok(()),
    }
}

fn take_due(entries: &mut Vec<(String, u64)>, tick: u64) -> Vec<Due> {
    let mut due = Vec::new();
    entries.retain(|(stage, at)| {
        let now = tick >= *at;
        if now {
            due.push(Due {
                stage: stage.clone(),
                at: *at,
            });
        }
        !now
    });
    due
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(stage: &str, tick: u64) -> (String, u64) {
        (stage.to_string(), tick)
    }

    fn due(stage: &str, tick: u64) -> Due {
        Due {
            stage: stage.into(),
            at: tick,
        }
    }

    #[test]
    fn an_entry_comes_due_once_when_its_tick_is_reached_or_passed() {
        let mut s = Schedule::new(&[at("pkf", 40), at("source", 10)], &[]);
        assert_eq!(s.due_swaps(9), vec![], "not yet");
        assert_eq!(s.due_swaps(10), vec![due("source", 10)]);
        assert_eq!(s.due_swaps(10), vec![], "once");
        // The launcher may wake a few ticks late: a tick passed still counts.
        assert_eq!(s.due_swaps(47), vec![due("pkf", 40)]);
        assert_eq!(s.due_swaps(1000), vec![], "all done");
    }

    #[test]
    fn entries_due_together_keep_the_order_given_and_swaps_and_kills_are_apart() {
        let mut s = Schedule::new(
            &[at("ransac", 5), at("features", 3), at("ransac", 8)],
            &[at("pkf", 4), at("control", 2)],
        );
        assert_eq!(s.due_kills(1), vec![]);
        assert_eq!(
            s.due_swaps(6),
            vec![due("ransac", 5), due("features", 3)],
            "the third is not due yet"
        );
        assert_eq!(s.due_kills(6), vec![due("pkf", 4), due("control", 2)]);
        assert_eq!(s.due_swaps(8), vec![due("ransac", 8)]);
        assert_eq!(s.due_kills(9), vec![]);
    }
}
