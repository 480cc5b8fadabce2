//! The last events, as the page and `/api/events` list them: each event
//! once, in its latest state, newest first; bounded. Pure.

use crate::events::{Event, EventKind, EventMessage};
use std::collections::VecDeque;

/// Events kept (the page shows ten; `/api/events?limit=` up to this).
pub const KEPT: usize = 100;

#[derive(Debug, Clone, Default)]
pub struct RecentEvents {
    /// Newest (by start) first.
    events: VecDeque<Event>,
    /// Events begun since the start (`new` messages).
    total: u64,
}

impl RecentEvents {
    pub fn record(&mut self, message: &EventMessage) {
        if message.kind == EventKind::New {
            self.total += 1;
        }
        let event = &message.after;
        match self.events.iter_mut().find(|e| e.id == event.id) {
            Some(kept) => *kept = event.clone(),
            None => {
                self.events.push_front(event.clone());
                self.events.truncate(KEPT);
            }
        }
    }

    pub fn total(&self) -> u64 {
        self.total
    }

    /// The newest `limit` events.
    pub fn newest(&self, limit: usize) -> Vec<Event> {
        self.events.iter().take(limit).cloned().collect()
    }

    pub fn find(&self, id: &str) -> Option<&Event> {
        self.events.iter().find(|e| e.id == id)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    fn message(kind: EventKind, id: &str, frames: u32) -> EventMessage {
        EventMessage {
            kind,
            before: None,
            after: crate::events::test_event(id, frames),
        }
    }

    #[test]
    fn keeps_each_event_once_in_its_latest_state_newest_first() {
        let mut r = RecentEvents::default();
        r.record(&message(EventKind::New, "a", 1));
        r.record(&message(EventKind::New, "b", 1));
        r.record(&message(EventKind::Update, "a", 5));
        r.record(&message(EventKind::End, "a", 6));
        let ids: Vec<_> = r.newest(10).into_iter().map(|e| (e.id, e.frames)).collect();
        assert_eq!(ids, vec![("b".to_string(), 1), ("a".to_string(), 6)]);
        assert_eq!(r.total(), 2);
        assert_eq!(r.newest(1).len(), 1);
        assert_eq!(r.find("a").unwrap().frames, 6);
        assert!(r.find("zz").is_none());
    }

    #[test]
    fn is_bounded() {
        let mut r = RecentEvents::default();
        for i in 0..(KEPT + 20) {
            r.record(&message(EventKind::New, &i.to_string(), 1));
        }
        assert_eq!(r.newest(usize::MAX).len(), KEPT);
        assert_eq!(r.total(), (KEPT + 20) as u64);
        assert_eq!(r.newest(1)[0].id, (KEPT + 19).to_string());
    }
}
