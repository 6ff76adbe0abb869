//! Connection slots: at most `max_connections` clients are served at once, and clients that merely hold
//! a slot — idle between requests, or never finishing their handshake — give it up to a new client, the
//! longest idle first, once idle for `evict_idle_after`. Sixteen clients that connect and wait can then no
//! longer lock everyone else out.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// One connection's state, shared by its thread (which updates it) and the accept loop (which reads it).
#[derive(Debug)]
pub struct ConnState {
    epoch: Instant,
    /// Milliseconds after `epoch` of the last sign of use: connect, a complete request, a reply sent.
    active_ms: AtomicU64,
    /// A request is arriving or being answered: never evicted then.
    busy: AtomicBool,
    evicted: AtomicBool,
}

impl ConnState {
    fn new(epoch: Instant) -> Self {
        let s = Self { epoch, active_ms: AtomicU64::new(0), busy: AtomicBool::new(false), evicted: AtomicBool::new(false) };
        s.touch();
        s
    }

    /// Marks the connection as used now.
    pub fn touch(&self) {
        self.active_ms.store(self.epoch.elapsed().as_millis() as u64, Ordering::SeqCst);
    }

    pub fn set_busy(&self, busy: bool) {
        self.busy.store(busy, Ordering::SeqCst);
    }

    /// How long since the connection was last used.
    pub fn idle_for(&self) -> Duration {
        let now = self.epoch.elapsed().as_millis() as u64;
        Duration::from_millis(now.saturating_sub(self.active_ms.load(Ordering::SeqCst)))
    }

    /// Whether the slot was given to another client: the connection is to close.
    pub fn evicted(&self) -> bool {
        self.evicted.load(Ordering::SeqCst)
    }
}

/// What [`Slots::admit`] decided.
pub enum Admission {
    /// A slot; `evicted` says whether an idle connection was closed to make it.
    Admitted { state: Arc<ConnState>, evicted: bool },
    /// Every slot is in use.
    Full,
}

/// The connection slots of one server.
#[derive(Debug)]
pub struct Slots {
    max: usize,
    evict_idle_after: Option<Duration>,
    epoch: Instant,
    /// In admission order.
    taken: Mutex<Vec<Arc<ConnState>>>,
}

impl Slots {
    pub fn new(max: usize, evict_idle_after: Option<Duration>) -> Self {
        Self { max, evict_idle_after, epoch: Instant::now(), taken: Mutex::new(Vec::new()) }
    }

    /// A slot for a new client: a free one, else the slot of the connection idle longest (and at least
    /// `evict_idle_after`), which is told to close.
    pub fn admit(&self) -> Admission {
        let mut taken = self.taken.lock().unwrap_or_else(|e| e.into_inner());
        let mut evicted = false;
        if taken.len() >= self.max {
            let Some(min_idle) = self.evict_idle_after else { return Admission::Full };
            let victim = taken
                .iter()
                .enumerate()
                .filter(|(_, s)| !s.busy.load(Ordering::SeqCst) && s.idle_for() >= min_idle)
                // The earliest last use; on a tie (the clock counts milliseconds) the first admitted, as
                // `taken` keeps admission order.
                .min_by_key(|(_, s)| s.active_ms.load(Ordering::SeqCst))
                .map(|(i, _)| i);
            let Some(i) = victim else { return Admission::Full };
            taken.remove(i).evicted.store(true, Ordering::SeqCst);
            evicted = true;
        }
        let state = Arc::new(ConnState::new(self.epoch));
        taken.push(state.clone());
        Admission::Admitted { state, evicted }
    }

    /// Frees the slot of a connection that ended (a no-op for an evicted one, whose slot is already gone).
    pub fn leave(&self, state: &Arc<ConnState>) {
        self.taken.lock().unwrap_or_else(|e| e.into_inner()).retain(|s| !Arc::ptr_eq(s, state));
    }

    pub fn in_use(&self) -> usize {
        self.taken.lock().unwrap_or_else(|e| e.into_inner()).len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn admitted(a: Admission) -> (Arc<ConnState>, bool) {
        match a {
            Admission::Admitted { state, evicted } => (state, evicted),
            Admission::Full => panic!("full"),
        }
    }

    /// The eviction threshold is far above the test's own delays (milliseconds), so a stalled, busy
    /// test machine cannot turn "not idle long enough" into "idle": only sleeps past it count.
    #[test]
    fn the_longest_idle_connection_gives_up_its_slot() {
        const AFTER: Duration = Duration::from_millis(400);
        let past_it = || std::thread::sleep(AFTER + Duration::from_millis(100));
        let slots = Slots::new(2, Some(AFTER));
        let (a, _) = admitted(slots.admit());
        let (b, _) = admitted(slots.admit());
        assert!(matches!(slots.admit(), Admission::Full), "nobody idle long enough yet");
        // Both idle past the threshold: a, admitted first (most likely in the same millisecond as b), goes.
        past_it();
        let (c, evicted) = admitted(slots.admit());
        assert!(evicted && a.evicted() && !b.evicted(), "a, idle longest, goes");
        assert_eq!(slots.in_use(), 2);
        slots.leave(&a);
        assert_eq!(slots.in_use(), 2, "an evicted connection's slot is already someone else's");
        // b is idle longest now, but busy: c goes instead.
        b.set_busy(true);
        past_it();
        let (d, evicted) = admitted(slots.admit());
        assert!(evicted && c.evicted() && !b.evicted(), "b is busy, so c goes");
        slots.leave(&d);
        assert_eq!(slots.in_use(), 1);
        b.set_busy(false);
        let before = b.idle_for();
        b.touch();
        assert!(b.idle_for() < before, "touch resets the idle time");
        let none = Slots::new(1, None);
        let _keep = admitted(none.admit());
        assert!(matches!(none.admit(), Admission::Full), "eviction off");
    }
}
