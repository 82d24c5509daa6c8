//! The order of `(episode, step)` messages a node answers. DDS does not
//! promise one publisher's samples across restarts, and a hostile or buggy
//! peer can send anything: a node decides on each message once, in step
//! order, and an episode left behind does not come back.

/// Where a message stands against the ones answered before.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Arrival {
    /// The next (or a later) step of the current episode.
    Next,
    /// The step answered last, again.
    Duplicate,
    /// An earlier step of the current episode, or a step of an episode left
    /// recently.
    Stale,
    /// A new episode: another id, or the current id back at step 0 (a
    /// restarted simulator).
    NewEpisode,
}

/// Episodes left recently; their late steps are [`Arrival::Stale`] (a few
/// suffice: only reordering in flight brings old ones back).
pub const RECENT_EPISODES: usize = 4;

/// The latest `(episode, step)` answered and the episodes left before it.
#[derive(Debug, Clone, Default)]
pub struct StepOrder {
    latest: Option<(u32, u32)>,
    /// Ids of the episodes left, newest first.
    recent: [Option<u32>; RECENT_EPISODES],
}

impl StepOrder {
    /// Classifies a message without changing anything.
    pub fn classify(&self, episode: u32, step: u32) -> Arrival {
        match self.latest {
            Some((cur, last)) if cur == episode => {
                if step == last {
                    Arrival::Duplicate
                } else if step == 0 {
                    Arrival::NewEpisode
                } else if step < last {
                    Arrival::Stale
                } else {
                    Arrival::Next
                }
            }
            _ if step != 0 && self.recent.contains(&Some(episode)) => Arrival::Stale,
            _ => Arrival::NewEpisode,
        }
    }

    /// Records that `(episode, step)`, classified as `arrival`, was answered
    /// (duplicates and stale messages change nothing).
    pub fn accept(&mut self, episode: u32, step: u32, arrival: Arrival) {
        match arrival {
            Arrival::NewEpisode => {
                if let Some((previous, _)) = self.latest.filter(|&(p, _)| p != episode) {
                    self.recent.rotate_right(1);
                    self.recent[0] = Some(previous);
                }
                self.latest = Some((episode, step));
            }
            Arrival::Next => self.latest = Some((episode, step)),
            Arrival::Duplicate | Arrival::Stale => {}
        }
    }

    /// The latest `(episode, step)` answered.
    pub fn latest(&self) -> Option<(u32, u32)> {
        self.latest
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn feed(order: &mut StepOrder, e: u32, s: u32) -> Arrival {
        let a = order.classify(e, s);
        order.accept(e, s, a);
        a
    }

    #[test]
    fn order_of_steps_and_episodes() {
        use Arrival::*;
        let mut o = StepOrder::default();
        assert_eq!(feed(&mut o, 5, 3), NewEpisode, "joining mid-episode");
        assert_eq!(feed(&mut o, 5, 3), Duplicate);
        assert_eq!(feed(&mut o, 5, 2), Stale);
        assert_eq!(feed(&mut o, 5, 4), Next);
        assert_eq!(feed(&mut o, 5, 40), Next, "a gap is still forward");
        assert_eq!(feed(&mut o, 6, 0), NewEpisode);
        assert_eq!(feed(&mut o, 5, 41), Stale, "episode 5 was left");
        assert_eq!(feed(&mut o, 6, 1), Next);
        assert_eq!(feed(&mut o, 6, 0), NewEpisode, "a restart at step 0");
        assert_eq!(feed(&mut o, 5, 0), NewEpisode, "an old id restarted");
        assert_eq!(o.latest(), Some((5, 0)));
        // Only the last RECENT_EPISODES ids are remembered.
        for e in 10..10 + RECENT_EPISODES as u32 {
            feed(&mut o, e, 0);
        }
        assert_eq!(feed(&mut o, 6, 7), NewEpisode);
    }
}
