//! Newest first under load, for the nodes that answer observations (policy
//! and inference). When observations arrive faster than a node can answer
//! them, answering each in turn makes every answer later than the one
//! before; instead the node takes everything that has arrived, keeps the
//! newest observation of each episode and answers only those. An
//! observation that a newer one of its episode replaced before its turn is
//! *superseded*: never answered (no command, no belief update), only
//! counted. DDS delivers one writer's samples in order, so the newest is
//! the one that arrived last.
//!
//! A node that keeps up never sees two observations of an episode waiting,
//! so nothing is superseded: lock-step and 20 Hz real time answer every step.

/// At most this many samples are taken from a subscription per turn, so
/// that a flood arriving as fast as it is taken cannot keep a node from
/// answering (the subscription's own KEEP_LAST history bounds it too).
pub const MAX_TAKEN_PER_TURN: usize = 256;

/// Observations waiting for their turn: at most one per episode.
#[derive(Debug)]
pub struct NewestFirst<T> {
    /// `(episode, observation)`, in the order each episode's first waiting
    /// observation arrived.
    waiting: Vec<(u32, T)>,
    superseded: u64,
}

impl<T> Default for NewestFirst<T> {
    fn default() -> Self {
        Self {
            waiting: Vec::with_capacity(4),
            superseded: 0,
        }
    }
}

impl<T> NewestFirst<T> {
    /// An observation of `episode` has arrived. A waiting observation of the
    /// same episode is superseded by it and returned.
    pub fn offer(&mut self, episode: u32, observation: T) -> Option<T> {
        match self.waiting.iter_mut().find(|(e, _)| *e == episode) {
            Some((_, waiting)) => {
                self.superseded += 1;
                Some(std::mem::replace(waiting, observation))
            }
            None => {
                self.waiting.push((episode, observation));
                None
            }
        }
    }

    /// Takes `first` and every sample `ready` yields at once (what has
    /// already arrived; at most [`MAX_TAKEN_PER_TURN`] in all): `keep` turns
    /// a readable sample into `(episode, observation)` to offer, `unreadable`
    /// gets the errors.
    pub fn take_ready<S, E>(
        &mut self,
        first: Result<S, E>,
        mut ready: impl FnMut() -> Option<Result<S, E>>,
        mut keep: impl FnMut(S) -> (u32, T),
        mut unreadable: impl FnMut(E),
    ) {
        let mut sample = Some(first);
        let mut taken = 0;
        while let Some(r) = sample.take() {
            match r {
                Ok(s) => {
                    let (episode, observation) = keep(s);
                    self.offer(episode, observation);
                }
                Err(e) => unreadable(e),
            }
            taken += 1;
            if taken < MAX_TAKEN_PER_TURN {
                sample = ready();
            }
        }
    }

    /// The next observation to answer: that of the episode waiting longest.
    pub fn next(&mut self) -> Option<T> {
        if self.waiting.is_empty() {
            None
        } else {
            Some(self.waiting.remove(0).1)
        }
    }

    /// Observations waiting.
    pub fn len(&self) -> usize {
        self.waiting.len()
    }

    pub fn is_empty(&self) -> bool {
        self.waiting.is_empty()
    }

    /// Observations superseded since the start.
    pub fn superseded(&self) -> u64 {
        self.superseded
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn drain(q: &mut NewestFirst<(u32, u32)>) -> Vec<(u32, u32)> {
        std::iter::from_fn(|| q.next()).collect()
    }

    #[test]
    fn one_at_a_time_nothing_is_superseded() {
        let mut q = NewestFirst::default();
        for step in 0..5 {
            assert_eq!(q.offer(7, (7, step)), None);
            assert_eq!(q.next(), Some((7, step)));
            assert!(q.is_empty());
        }
        assert_eq!(q.superseded(), 0);
    }

    #[test]
    fn a_backlog_is_answered_by_its_newest_observation_per_episode() {
        let mut q = NewestFirst::default();
        for step in 0..10 {
            q.offer(1, (1, step));
        }
        assert_eq!(q.len(), 1);
        assert_eq!(q.superseded(), 9);
        assert_eq!(drain(&mut q), [(1, 9)]);
        // The next burst crosses into a new episode: the last step of the old
        // one and the newest of the new one, in the order they began waiting.
        for step in 10..12 {
            q.offer(1, (1, step));
        }
        for step in 0..3 {
            q.offer(2, (2, step));
        }
        assert_eq!(q.offer(1, (1, 12)), Some((1, 11)));
        assert_eq!(drain(&mut q), [(1, 12), (2, 2)]);
        assert_eq!(q.superseded(), 9 + 1 + 2 + 1);
    }

    #[test]
    fn take_ready_takes_what_has_arrived_up_to_the_cap() {
        let mut q = NewestFirst::default();
        // Step 3 is unreadable; the rest of episode 4 is superseded by step 5.
        let mut arrived = (1..6).map(|s| if s == 3 { Err(s) } else { Ok((4, s)) });
        let mut errors = Vec::new();
        q.take_ready(
            Ok((4, 0)),
            || arrived.next(),
            |o| (o.0, o),
            |e| errors.push(e),
        );
        assert_eq!(errors, [3]);
        assert_eq!(drain(&mut q), [(4, 5)]);
        assert_eq!(q.superseded(), 4);
        // A source that never runs dry: one turn takes MAX_TAKEN_PER_TURN.
        let mut q = NewestFirst::default();
        let mut taken = 0;
        let endless = || {
            taken += 1;
            Some(Ok::<_, ()>((taken % 3, taken)))
        };
        q.take_ready(Ok((0, 0)), endless, |o| o, |_| {});
        assert_eq!(taken as usize, MAX_TAKEN_PER_TURN - 1);
        assert_eq!(q.len(), 3);
        assert_eq!(q.superseded(), MAX_TAKEN_PER_TURN as u64 - 3);
    }

    #[test]
    fn the_last_arrival_wins_even_when_its_step_is_older() {
        // Step 0 again is a restarted simulator (see step_order): the last
        // arrival is the newest, whatever its step.
        let mut q = NewestFirst::default();
        q.offer(3, (3, 40));
        q.offer(3, (3, 0));
        assert_eq!(drain(&mut q), [(3, 0)]);
        assert_eq!(q.superseded(), 1);
    }
}
