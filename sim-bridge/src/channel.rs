//! The iceoryx2 ports that carry one sidecar's requests and replies, and the adaptive
//! spin-then-block wait for a reply (DESIGN.md, "Waiting").

use crate::error::{BridgeError, Result};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use std::time::{Duration, Instant};

/// The iceoryx2 service type of every port: the thread-safe IPC flavour, so a pool can move
/// to another thread (a background evaluator). It interoperates with Python's `Ipc`.
pub(crate) type Svc = ipc_threadsafe::Service;
/// A received message.
pub(crate) type Reply = Sample<Svc, [u8], ()>;

/// The node of one pool.
pub(crate) fn create_node() -> Result<Node<Svc>> {
    // iceoryx2 warns on stderr that it runs without a config file; that is intended here.
    static LOG: std::sync::Once = std::sync::Once::new();
    LOG.call_once(|| set_log_level_from_env_or(LogLevel::Error));
    let node = NodeBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Svc>()
        .map_err(|e| BridgeError::ipc("creating the iceoryx2 node", e))?;
    // Dead nodes (e.g. sidecars killed with SIGKILL by an earlier run) leave shared memory
    // and service entries behind; remove them before we create anything new.
    let state = node.try_cleanup_dead_nodes();
    if state.cleanups > 0 || state.failed_cleanups > 0 {
        tracing::debug!(
            cleaned = state.cleanups,
            failed = state.failed_cleanups,
            "cleaned stale iceoryx2 resources of dead nodes"
        );
    }
    Ok(node)
}

/// How long to poll for a reply before blocking on the event listener.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SpinPolicy {
    /// Never spin: block on the listener at once (lowest CPU, highest latency).
    Block,
    /// Spin for a fixed budget.
    Fixed(Duration),
    /// Spin for about four times the recent reply time (at least 50 µs), at most `max`: a
    /// sidecar that answers in 40 µs is caught while spinning, one that takes 50 ms is waited
    /// for asleep.
    Adaptive { max: Duration },
}

impl Default for SpinPolicy {
    fn default() -> Self {
        SpinPolicy::Adaptive {
            max: Duration::from_micros(2000),
        }
    }
}

/// How long the wait polls without yielding the core.
const HOT_SPIN: Duration = Duration::from_micros(20);

pub(crate) struct Channel {
    publisher: Publisher<Svc, [u8], ()>,
    subscriber: Subscriber<Svc, [u8], ()>,
    notifier: Notifier<Svc>,
    listener: Listener<Svc>,
    /// Exponential moving average of the reply time, in seconds.
    reply_ema: f64,
}

/// Outcome of waiting for a reply.
pub(crate) enum Wait {
    Reply(Reply),
    /// The liveness check said the peer is gone.
    Dead,
    TimedOut,
}

impl Channel {
    pub fn open(node: &Node<Svc>, base: &str) -> Result<Channel> {
        let name = |suffix: &str| -> Result<ServiceName> {
            ServiceName::new(&format!("{base}/{suffix}"))
                .map_err(|e| BridgeError::ipc(format!("service name {base}/{suffix}"), e))
        };
        let ctx = |what: &str| format!("opening {base}/{what}");
        let pubsub = |suffix: &str| {
            node.service_builder(&name(suffix)?)
                .publish_subscribe::<[u8]>()
                .max_publishers(1)
                .max_subscribers(1)
                .history_size(0)
                .subscriber_max_buffer_size(4)
                .max_nodes(4)
                .open()
                .map_err(|e| BridgeError::ipc(ctx(suffix), e))
        };
        let req = pubsub("req")?;
        let rsp = pubsub("rsp")?;
        let event = |suffix: &str| {
            node.service_builder(&name(suffix)?)
                .event()
                .open()
                .map_err(|e| BridgeError::ipc(ctx(suffix), e))
        };
        let req_evt = event("req-evt")?;
        let rsp_evt = event("rsp-evt")?;
        Ok(Channel {
            publisher: req
                .publisher_builder()
                .initial_max_slice_len(4096)
                .allocation_strategy(AllocationStrategy::PowerOfTwo)
                .create()
                .map_err(|e| BridgeError::ipc(ctx("req publisher"), e))?,
            subscriber: rsp
                .subscriber_builder()
                .create()
                .map_err(|e| BridgeError::ipc(ctx("rsp subscriber"), e))?,
            notifier: req_evt
                .notifier_builder()
                .create()
                .map_err(|e| BridgeError::ipc(ctx("req-evt notifier"), e))?,
            listener: rsp_evt
                .listener_builder()
                .create()
                .map_err(|e| BridgeError::ipc(ctx("rsp-evt listener"), e))?,
            reply_ema: 0.0,
        })
    }

    /// Publishes one message and wakes the sidecar.
    pub fn send(&mut self, msg: &[u8]) -> Result<()> {
        let sample = self
            .publisher
            .loan_slice_uninit(msg.len())
            .map_err(|e| BridgeError::ipc("loaning a request sample", e))?;
        sample
            .write_from_slice(msg)
            .send()
            .map_err(|e| BridgeError::ipc("sending a request", e))?;
        self.notifier
            .notify()
            .map_err(|e| BridgeError::ipc("notifying the sidecar", e))?;
        Ok(())
    }

    /// Waits for the next reply: spins per `spin`, then blocks on the listener in slices of
    /// `poll`, asking `alive()` after each slice, until `timeout` has passed since `sent`.
    pub fn wait(
        &mut self,
        sent: Instant,
        spin: SpinPolicy,
        poll: Duration,
        timeout: Duration,
        mut alive: impl FnMut() -> bool,
    ) -> Result<Wait> {
        let budget = match spin {
            SpinPolicy::Block => Duration::ZERO,
            SpinPolicy::Fixed(d) => d,
            SpinPolicy::Adaptive { max } => {
                Duration::from_secs_f64((4.0 * self.reply_ema).max(50e-6)).min(max)
            }
        };
        // Poll with CPU pause hints for the first few microseconds (a no-op reply takes
        // about 5 µs), then yield the core between polls so that a sidecar still stepping on
        // this core is not starved.
        let spin_until = sent + budget;
        let hot_until = sent + HOT_SPIN.min(budget);
        loop {
            if let Some(s) = self.try_receive()? {
                return Ok(Wait::Reply(self.got(sent, s)));
            }
            let now = Instant::now();
            if now >= spin_until {
                break;
            }
            if now < hot_until {
                for _ in 0..2 {
                    std::hint::spin_loop();
                }
            } else {
                std::thread::yield_now();
            }
        }
        loop {
            if let Some(s) = self.try_receive()? {
                return Ok(Wait::Reply(self.got(sent, s)));
            }
            let left = timeout.saturating_sub(sent.elapsed());
            if left.is_zero() {
                return Ok(Wait::TimedOut);
            }
            self.listener
                .timed_wait(|_| {}, poll.min(left))
                .map_err(|e| BridgeError::ipc("waiting on the reply event", e))?;
            if let Some(s) = self.try_receive()? {
                return Ok(Wait::Reply(self.got(sent, s)));
            }
            if !alive() {
                return Ok(Wait::Dead);
            }
        }
    }

    fn try_receive(&self) -> Result<Option<Reply>> {
        self.subscriber
            .receive()
            .map_err(|e| BridgeError::ipc("receiving a reply", e))
    }

    fn got(&mut self, sent: Instant, s: Reply) -> Reply {
        let t = sent.elapsed().as_secs_f64();
        self.reply_ema = if self.reply_ema == 0.0 {
            t
        } else {
            0.9 * self.reply_ema + 0.1 * t
        };
        s
    }
}
