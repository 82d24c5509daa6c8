//! Newest first under load, for the nodes that answer observations (policy
//! and inference). When observations arrive faster than a node can answer
//! them, answering each in turn makes every answer later than the one
//! before; instead the node takes everything that has arrived and answers
//! only the newest observation of each episode. The others are
//! *superseded*: they get no answer, only a count; the inference node still
//! feeds them to its belief filter (cheap, and the belief of the newest
//! stays exact), the policy drops them (no decision, no COLA step). DDS
//! delivers one writer's samples in order, so the newest is the one that
//! arrived last.
//!
//! A node that keeps up never holds two observations of an episode, so
//! nothing is superseded: lock-step and 20 Hz real time answer every step.

use std::collections::VecDeque;

/// At most this many samples are taken from a subscription per turn, so
/// that a flood arriving as fast as it is taken cannot keep a node from
/// answering (the subscription's own KEEP_LAST history bounds it too).
pub const MAX_TAKEN_PER_TURN: usize = 256;

/// What to do with the next observation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Turn<T> {
    /// The newest waiting observation of its episode: answer it.
    Answer(T),
    /// A newer observation of its episode is waiting: do not answer it.
    Superseded(T),
}

/// The observations taken in one turn, in arrival order.
#[derive(Debug)]
pub struct NewestFirst<T> {
    /// `(episode, observation)`.
    waiting: VecDeque<(u32, T)>,
    superseded: u64,
}

impl<T> Default for NewestFirst<T> {
    fn default() -> Self {
        Self {
            waiting: VecDeque::with_capacity(MAX_TAKEN_PER_TURN),
            superseded: 0,
        }
    }
}

impl<T> NewestFirst<T> {
    /// An observation of `episode` has arrived.
    pub fn offer(&mut self, episode: u32, observation: T) {
        self.waiting.push_back((episode, observation));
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

    /// The next observation in arrival order, and whether to answer it.
    pub fn next_turn(&mut self) -> Option<Turn<T>> {
        let (episode, observation) = self.waiting.pop_front()?;
        if self.waiting.iter().any(|(e, _)| *e == episode) {
            self.superseded += 1;
            Some(Turn::Superseded(observation))
        } else {
            Some(Turn::Answer(observation))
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
    use Turn::{Answer, Superseded};

    fn drain<T>(q: &mut NewestFirst<T>) -> Vec<Turn<T>> {
        std::iter::from_fn(|| q.next_turn()).collect()
    }

    #[test]
    fn one_at_a_time_every_observation_is_answered() {
        let mut q = NewestFirst::default();
        for step in 0..5 {
            q.offer(7, step);
            assert_eq!(drain(&mut q), [Answer(step)]);
        }
        assert_eq!(q.superseded(), 0);
    }

    #[test]
    fn a_backlog_is_answered_by_its_newest_observation_per_episode() {
        let mut q = NewestFirst::default();
        for step in 0..4 {
            q.offer(1, (1, step));
        }
        assert_eq!(
            drain(&mut q),
            [
                Superseded((1, 0)),
                Superseded((1, 1)),
                Superseded((1, 2)),
                Answer((1, 3))
            ]
        );
        assert_eq!(q.superseded(), 3);
        // A burst across an episode boundary, and back (two simulators):
        // each episode's last arrival is answered, all in arrival order.
        for (e, s) in [(1, 4), (2, 0), (2, 1), (1, 5), (2, 2)] {
            q.offer(e, (e, s));
        }
        assert_eq!(
            drain(&mut q),
            [
                Superseded((1, 4)),
                Superseded((2, 0)),
                Superseded((2, 1)),
                Answer((1, 5)),
                Answer((2, 2))
            ]
        );
        assert_eq!(q.superseded(), 6);
        assert!(q.is_empty());
    }

    #[test]
    fn take_ready_takes_what_has_arrived_up_to_the_cap() {
        let mut q = NewestFirst::default();
        // Step 3 is unreadable; the others wait in arrival order.
        let mut arrived = (1..6).map(|s| if s == 3 { Err(s) } else { Ok((4, s)) });
        let mut errors = Vec::new();
        q.take_ready(
            Ok((4, 0)),
            || arrived.next(),
            |o| (o.0, o.1),
            |e| errors.push(e),
        );
        assert_eq!(errors, [3]);
        assert_eq!(q.len(), 5);
        assert_eq!(drain(&mut q).last(), Some(&Answer(5)));
        assert_eq!(q.superseded(), 4);
        // A source that never runs dry: one turn takes MAX_TAKEN_PER_TURN.
        let mut taken = 0u32;
        let endless = || {
            taken += 1;
            Some(Ok::<_, ()>(taken))
        };
        q.take_ready(Ok(0), endless, |s| (s % 3, s), |_| {});
        assert_eq!(taken as usize, MAX_TAKEN_PER_TURN - 1);
        assert_eq!(q.len(), MAX_TAKEN_PER_TURN);
        let answered = drain(&mut q)
            .into_iter()
            .filter(|t| matches!(t, Answer(_)))
            .count();
        assert_eq!(answered, 3, "one per episode");
    }
}
