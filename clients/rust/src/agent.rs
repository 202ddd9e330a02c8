//! `AgentClient`: asks an agent service (`fowm-agent serve`) for actions and reports transitions,
//! over the same trusted request path as env requests (replies only from the agent's session).

use crate::client::Client;
use fowm_proto::{
    ActReply, ActRequest, AgentOp, AgentStatus, Array, Empty, Error, Observation, ObserveReply,
    ObserveRequest, SaveReply,
};

/// A connection to the agent service `name`.
#[derive(Clone)]
pub struct AgentClient {
    client: Client,
    name: String,
}

impl AgentClient {
    /// The agent `name` of `client`'s namespace.
    pub fn new(client: Client, name: &str) -> Self {
        Self { client, name: name.to_owned() }
    }

    fn call<Req: serde::Serialize, Rep: serde::de::DeserializeOwned>(
        &self,
        op: AgentOp,
        body: &Req,
    ) -> Result<Rep, Error> {
        let key = self.client.keys().agent_op(&self.name, op);
        self.client.request_agent(&self.name, &key, body, &format!("{} reply", op.as_str()))
    }

    /// The action for `obs`; `t0` marks an episode's first step, `eval` acts without noise.
    pub fn act(&self, obs: &Observation, t0: bool, eval: bool) -> Result<Vec<f32>, Error> {
        let owner = Some(self.client.id().to_owned());
        let reply: ActReply =
            self.call(AgentOp::Act, &ActRequest { obs: obs.clone(), t0, eval, owner })?;
        Ok(reply.action.to_f32_vec())
    }

    /// Reports one transition of this client's episode.
    pub fn observe(&self, transition: &ObserveRequest) -> Result<ObserveReply, Error> {
        self.call(AgentOp::Observe, transition)
    }

    /// Progress, and the loop's contract: the env options it was trained with, the observation
    /// fields it takes and its episodes' length.
    pub fn status(&self) -> Result<AgentStatus, Error> {
        self.call(AgentOp::Status, &Empty {})
    }

    /// Has a learning agent write a new checkpoint beside the one it serves (which it keeps); one
    /// that does not learn writes nothing and names the checkpoint it serves.
    pub fn save(&self) -> Result<SaveReply, Error> {
        self.call(AgentOp::Save, &Empty {})
    }

    /// An action array as `observe` takes it.
    pub fn action_array(action: &[f32]) -> Array {
        Array::from_f32(action.to_vec())
    }
}
