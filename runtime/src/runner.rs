//! A [`Session`] on a thread of its own that owns the device and runs requests one after another,
//! so several callers (the server's connections, Python threads) share one GPU without
//! interleaving their steps, and a caller can wait without holding anything (a socket's pings,
//! the Python GIL).

use crate::error::{Error, Result};
use crate::metadata::Metadata;
use crate::request::Request;
use crate::session::{Options, Reply, Session, Steps};
use std::sync::{mpsc, Arc};

/// Where a request's answer goes: a channel (`submit`), or whatever a caller brings (the server's
/// async connections bring theirs).
pub trait Answer: Send + 'static {
    /// Whether the caller still waits for the answer. A request whose caller has gone (a client that
    /// disconnected while it waited in the queue) is dropped unrun.
    fn wanted(&self) -> bool {
        true
    }
    fn send(self: Box<Self>, answer: Result<Reply>);
}

impl Answer for mpsc::Sender<Result<Reply>> {
    fn send(self: Box<Self>, answer: Result<Reply>) {
        // A caller that stopped waiting does not want it.
        let _ = mpsc::Sender::send(&self, answer);
    }
}

enum Job {
    Act {
        request: Request,
        answer: Box<dyn Answer>,
    },
    /// Several requests as batches (`Steps::act_batch`), answered together.
    Batch {
        requests: Vec<Request>,
        done: mpsc::Sender<Vec<Result<Reply>>>,
    },
    /// Compile a geometry ahead of its first request (`Steps::prepare`).
    Prepare {
        view_sizes: Vec<(usize, usize)>,
        with_state: bool,
        done: mpsc::Sender<Result<()>>,
    },
}

/// A running policy thread. Cloning gives another handle to the same thread; the thread ends when
/// the last handle is dropped.
#[derive(Clone)]
pub struct Runner {
    queue: mpsc::Sender<Job>,
    /// The device thread, joined by the last handle's `close`.
    thread: Arc<std::thread::JoinHandle<()>>,
    pub metadata: Metadata,
}

impl Runner {
    /// Start the thread; returns once the policy is loaded (or failed to load).
    pub fn start(opts: Options) -> Result<Runner> {
        let (queue, jobs) = mpsc::channel::<Job>();
        let (ready_tx, ready) = mpsc::channel::<Result<Metadata>>();
        let thread = std::thread::Builder::new()
            .name("worldtokens-device".into())
            .spawn(move || match Session::open(&opts) {
                Ok(session) => {
                    let _ = ready_tx.send(Ok(session.metadata.clone()));
                    let mut steps = Steps::new(&session);
                    for job in jobs {
                        match job {
                            Job::Act { request, answer } if answer.wanted() => {
                                let reply = steps.act(&request);
                                answer.send(reply);
                            }
                            Job::Act { .. } => {}
                            Job::Batch { requests, done } => {
                                let _ = done.send(steps.act_batch(&requests));
                            }
                            Job::Prepare { view_sizes, with_state, done } => {
                                let _ = done.send(steps.prepare(&view_sizes, with_state));
                            }
                        }
                    }
                }
                Err(e) => {
                    let _ = ready_tx.send(Err(e));
                }
            })
            .map_err(|e| stopped(format!("cannot start the policy thread: {e}")))?;
        let metadata = ready.recv().map_err(|_| stopped("the policy thread stopped while loading".into()))??;
        Ok(Runner { queue, thread: Arc::new(thread), metadata })
    }

    /// Queue a request; the answer arrives on the returned channel.
    pub fn submit(&self, request: Request) -> Result<mpsc::Receiver<Result<Reply>>> {
        let (reply, rx) = mpsc::channel();
        self.submit_to(request, Box::new(reply))?;
        Ok(rx)
    }

    /// Queue a request whose answer goes to `answer`, in arrival order with every other.
    pub fn submit_to(&self, request: Request, answer: Box<dyn Answer>) -> Result<()> {
        self.queue.send(Job::Act { request, answer }).map_err(|_| gone())
    }

    /// Run requests as batches (those of one view geometry in one step, `Steps::act_batch`) and
    /// wait for every answer, each in its request's place.
    pub fn act_batch(&self, requests: Vec<Request>) -> Result<Vec<Result<Reply>>> {
        let (done, rx) = mpsc::channel();
        self.queue.send(Job::Batch { requests, done }).map_err(|_| gone())?;
        rx.recv().map_err(|_| gone())
    }

    /// Compile the step for views of these sizes (`(width, height)` per camera) now, in the
    /// queue's order, and wait until it is ready (`Steps::prepare`).
    pub fn prepare(&self, view_sizes: Vec<(usize, usize)>, with_state: bool) -> Result<()> {
        let (done, rx) = mpsc::channel();
        self.queue.send(Job::Prepare { view_sizes, with_state, done }).map_err(|_| gone())?;
        rx.recv().map_err(|_| gone())?
    }

    /// Run a request and wait for its answer.
    pub fn act(&self, request: Request) -> Result<Reply> {
        self.submit(request)?.recv().map_err(|_| gone())?
    }
}

impl Runner {
    /// Drop this handle and, when it is the last one, wait until the device thread has run what
    /// was queued and released the device (a plain drop lets the thread finish on its own, which
    /// a library caller that unloads or exits next must not do).
    pub fn close(self) {
        let Runner { queue, thread, .. } = self;
        drop(queue);
        if let Ok(handle) = Arc::try_unwrap(thread) {
            // A panic on the device thread has already answered its callers with `gone()`.
            let _ = handle.join();
        }
    }
}

fn stopped(message: String) -> Error {
    Error::Stopped(message)
}

fn gone() -> Error {
    stopped("the policy thread has stopped".into())
}
