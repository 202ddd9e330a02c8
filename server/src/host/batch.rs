//! A batch: its items fanned out to their instances' workers and gathered into one reply.

use super::*;

impl Host {
    /// Runs a batch: each item goes to its instance's worker at once, so that the instances step
    /// in parallel; `reply` gets the encoded `batch` reply when the last item is done. A batch
    /// whose reply would exceed the message limit is refused whole with `too_large`.
    pub fn dispatch_batch(
        &self,
        caller: &Requester,
        body: &[u8],
        reply: ReplyFn,
        deadline: Option<Instant>,
        number: u64,
    ) {
        let request: BatchRequest = match decode(body, "batch request") {
            Ok(request) => request,
            Err(e) => return reply(Err(e)),
        };
        if let Err(e) = check_batch(&request.items) {
            return reply(Err(e));
        }
        let reply_bytes: u64 = {
            let table = lock(&self.table);
            let bytes = |id| table.workers.get(id).map_or(0, |w| w.observation_bytes);
            request.items.iter().map(|item| bytes(&item.env_id)).sum()
        };
        if reply_bytes > self.limits.max_message_bytes as u64 {
            return reply(Err(Error::new(
                ErrorCode::TooLarge,
                format!(
                    "the reply to this batch would hold about {} MiB of observations, more than \
                     this server's {} MiB messages: split it",
                    reply_bytes >> 20,
                    self.limits.max_message_bytes >> 20
                ),
            )));
        }
        let n = request.items.len();
        if n == 0 {
            return reply(Ok(encode_batch_reply(&[])));
        }
        let gather = Arc::new(Gather {
            results: Mutex::new(vec![None; n]),
            left: AtomicU64::new(n as u64),
            reply: Mutex::new(Some(reply)),
        });
        for (index, item) in request.items.into_iter().enumerate() {
            let (op, body) = match item.op {
                BatchOp::Reset => (EnvOp::Reset, encode(&ResetRequest { seed: item.seed })),
                BatchOp::Step => {
                    let action = item.action.expect("check_batch saw an action");
                    (EnvOp::Step, encode(&StepRequest { action, autoreset: item.autoreset }))
                }
            };
            let gather = gather.clone();
            let reply = Box::new(move |result| gather.put(index, result));
            let job = Job { op, body, reply, deadline, request: number };
            self.dispatch(caller, item.env_id, job);
        }
    }
}

/// A batch is at most `BatchRequest::MAX_ITEMS` items of distinct instances; a step carries an
/// action and a reset none.
fn check_batch(items: &[BatchItem]) -> Result<(), Error> {
    if items.len() > BatchRequest::MAX_ITEMS {
        return Err(Error::bad_request(format!(
            "a batch holds at most {} items, this one {}",
            BatchRequest::MAX_ITEMS,
            items.len()
        )));
    }
    let mut seen = HashSet::with_capacity(items.len());
    for (index, item) in items.iter().enumerate() {
        if !seen.insert(item.env_id) {
            return Err(Error::bad_request(format!(
                "batch item {index}: env {} appears twice",
                item.env_id
            )));
        }
        match (item.op, &item.action) {
            (BatchOp::Step, None) => {
                return Err(Error::bad_request(format!(
                    "batch item {index}: a step needs an action"
                )))
            }
            (BatchOp::Reset, Some(_)) => {
                return Err(Error::bad_request(format!(
                    "batch item {index}: a reset takes no action"
                )))
            }
            (BatchOp::Reset, None) if item.autoreset => {
                return Err(Error::bad_request(format!(
                    "batch item {index}: autoreset is for steps"
                )))
            }
            _ => {}
        }
    }
    Ok(())
}

/// One batch item's encoded result, or its error.
type ItemResult = Result<Vec<u8>, Error>;

/// Collects a batch's results as its items finish, and replies once all have.
struct Gather {
    results: Mutex<Vec<Option<ItemResult>>>,
    left: AtomicU64,
    reply: Mutex<Option<ReplyFn>>,
}

impl Gather {
    fn put(&self, index: usize, result: ItemResult) {
        self.results.lock().unwrap_or_else(|p| p.into_inner())[index] = Some(result);
        if self.left.fetch_sub(1, Ordering::AcqRel) == 1 {
            let results: Vec<_> =
                std::mem::take(&mut *self.results.lock().unwrap_or_else(|p| p.into_inner()))
                    .into_iter()
                    .flatten()
                    .collect();
            if let Some(reply) = self.reply.lock().unwrap_or_else(|p| p.into_inner()).take() {
                reply(Ok(encode_batch_reply(&results)));
            }
        }
    }
}
