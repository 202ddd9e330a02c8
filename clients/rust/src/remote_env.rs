//! `RemoteEnv`: an env instance hosted by a fowm server, behind the same `Env` trait as local envs.

use crate::client::Client;
use fowm_envs::Env;
use fowm_proto::{
    Array, EnvId, EnvOp, EnvOptions, EnvSpec, Error, ErrorCode, ExpertReply, MakeReply,
    MakeRequest, RenderReply, RenderRequest, ResetOutcome, ResetRequest, ServerOp, StepOutcome,
    StepRequest,
};

/// Making remote envs (here rather than in `client`, which knows nothing of envs).
impl Client {
    /// Makes an env instance of `task` with the default options on `server` (or on any server).
    pub fn make(&self, server: Option<&str>, task: &str) -> Result<RemoteEnv, Error> {
        self.make_with(server, task, &EnvOptions::default())
    }

    /// Makes an env instance of `task` with `options` on `server` (or on any server when `None`).
    pub fn make_with(
        &self,
        server: Option<&str>,
        task: &str,
        options: &EnvOptions,
    ) -> Result<RemoteEnv, Error> {
        let server = match server {
            Some(s) => s.to_owned(),
            None => self.any_server()?,
        };
        let request = MakeRequest {
            task: task.to_owned(),
            options: options.clone(),
            owner: Some(self.id().to_owned()),
        };
        let key = self.keys().server_op(&server, ServerOp::Make);
        let reply: MakeReply = self.request(&server, &key, &request, "make reply")?;
        Ok(RemoteEnv::new(self.clone(), server, reply.env_id, reply.spec))
    }
}

/// One env instance on a server. Dropping it closes the instance (best effort).
pub struct RemoteEnv {
    client: Client,
    server: String,
    env_id: EnvId,
    spec: EnvSpec,
    keys: [String; 7],
    closed: bool,
}

impl RemoteEnv {
    pub(crate) fn new(client: Client, server: String, env_id: EnvId, spec: EnvSpec) -> Self {
        let key = |op| client.keys().env_op(&server, env_id, op);
        let keys = [
            key(EnvOp::Reset),
            key(EnvOp::Step),
            key(EnvOp::Spec),
            key(EnvOp::Close),
            key(EnvOp::Expert),
            key(EnvOp::Render),
            key(EnvOp::Estop),
        ];
        Self { client, server, env_id, spec, keys, closed: false }
    }

    /// The server hosting this instance.
    pub fn server(&self) -> &str {
        &self.server
    }

    /// The instance's id on its server.
    pub fn env_id(&self) -> EnvId {
        self.env_id
    }

    /// Asks the server for the spec again (it is also cached from `make`).
    pub fn fetch_spec(&self) -> Result<EnvSpec, Error> {
        self.client.request(&self.server, &self.keys[2], &fowm_proto::Empty {}, "spec reply")
    }

    fn ensure_open(&self) -> Result<(), Error> {
        if self.closed {
            return Err(Error::new(
                ErrorCode::UnknownEnv,
                format!("env {} was closed", self.env_id),
            ));
        }
        Ok(())
    }
}

impl Env for RemoteEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<ResetOutcome, Error> {
        self.ensure_open()?;
        self.client.request(&self.server, &self.keys[0], &ResetRequest { seed }, "reset reply")
    }

    fn step(&mut self, action: &[f32]) -> Result<StepOutcome, Error> {
        self.ensure_open()?;
        self.client.request(
            &self.server,
            &self.keys[1],
            &StepRequest::new(Array::from_f32(action.to_vec())),
            "step reply",
        )
    }

    fn expert_action(&mut self) -> Result<Vec<f32>, Error> {
        self.ensure_open()?;
        let reply: ExpertReply = self.client.request(
            &self.server,
            &self.keys[4],
            &fowm_proto::Empty {},
            "expert reply",
        )?;
        reply
            .action
            .as_f32()
            .map(<[f32]>::to_vec)
            .ok_or_else(|| Error::internal("the expert action is not float32"))
    }

    fn render(&mut self, size: u32) -> Result<Array, Error> {
        self.ensure_open()?;
        let reply: RenderReply = self.client.request(
            &self.server,
            &self.keys[5],
            &RenderRequest { size },
            "render reply",
        )?;
        Ok(reply.rgb)
    }

    fn emergency_stop(&mut self) -> Result<(), Error> {
        self.ensure_open()?;
        self.client
            .request::<_, fowm_proto::Empty>(
                &self.server,
                &self.keys[6],
                &fowm_proto::Empty {},
                "estop reply",
            )
            .map(|_| ())
    }

    fn close(&mut self) -> Result<(), Error> {
        if self.closed {
            return Ok(());
        }
        self.closed = true;
        let close = || {
            self.client.request::<_, fowm_proto::Empty>(
                &self.server,
                &self.keys[3],
                &fowm_proto::Empty {},
                "close reply",
            )
        };
        match close() {
            // The reply was lost (docs/server.md, "Known limits"): closing again either closes
            // it or finds it closed by the first request.
            Err(e) if e.code == ErrorCode::Unavailable => match close() {
                Err(again) if again.code == ErrorCode::UnknownEnv => Ok(()),
                result => result.map(drop),
            },
            result => result.map(drop),
        }
    }
}

impl Drop for RemoteEnv {
    /// Sends `close` without waiting for the reply, so dropping never blocks on a gone server.
    fn drop(&mut self) {
        if !self.closed {
            self.client.send(&self.keys[3], &fowm_proto::Empty {});
        }
    }
}
