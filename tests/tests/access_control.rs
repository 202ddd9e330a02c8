//! The access-control and TLS configuration of docs/server.md, run as the doc shows it (the files
//! are read from the doc; only their `/etc/fowm/` paths change): a router that authenticates every
//! session and enforces zenoh's access control over TLS, a server connecting as `server`, a client
//! `alice`, and two accounts that try to pose as servers: `bob`, a client, and `mallory`, on no
//! list. Each client account sends requests as itself only, and shares one quota over all its
//! key pairs. Loopback only, with certificates generated here, multicast scouting off.

use fowm_client::AgentClient;
use fowm_client::{Client, Mode, SessionOptions};
use fowm_envs::Env;
use fowm_proto::{encode, Keys, Observation, ServerOp, StepOutcome};
use fowm_tests::{eventually, on_a_free_port, workspace_binary, ReadyProcess, ServerProcess};
use std::path::Path;
use std::process::Command;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;
use zenoh::Wait;

/// The namespace the doc's key expressions name (the default).
const NAMESPACE: &str = "fowm";

const DOC: &str = include_str!("../../docs/server.md");

/// The doc's fenced block that follows `anchor` (its text up to the closing fence).
fn doc_block(anchor: &str, fence: &str) -> String {
    let from = DOC.find(anchor).unwrap_or_else(|| panic!("docs/server.md has no {anchor:?}"));
    let open = format!("```{fence}\n");
    let start = from + DOC[from..].find(&open).expect("a fenced block follows") + open.len();
    let end = start + DOC[start..].find("```").expect("the block is closed");
    DOC[start..end].to_owned()
}

/// The doc's JSON5 file `name`: the block that starts with the comment `// NAME`.
fn doc_json5(name: &str) -> String {
    let block = doc_block(&format!("```json5\n// {name}\n"), "json5");
    assert!(block.starts_with(&format!("// {name}\n")));
    block
}

/// A CA, and a certificate for `localhost` signed by it: `ca.crt`, `router.crt`, `router.key`.
fn write_certificates(dir: &Path) {
    use rcgen::{BasicConstraints, CertificateParams, DnType, IsCa, Issuer, KeyPair};
    use rcgen::{ExtendedKeyUsagePurpose, KeyUsagePurpose};
    let mut ca = CertificateParams::new(Vec::<String>::new()).unwrap();
    ca.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca.distinguished_name.push(DnType::CommonName, "fowm test CA");
    ca.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::DigitalSignature];
    let ca_key = KeyPair::generate().unwrap();
    let ca_cert = ca.self_signed(&ca_key).unwrap();
    let issuer = Issuer::new(ca, ca_key);
    let mut leaf = CertificateParams::new(vec!["localhost".to_owned()]).unwrap();
    leaf.distinguished_name.push(DnType::CommonName, "localhost");
    leaf.key_usages = vec![KeyUsagePurpose::DigitalSignature];
    leaf.extended_key_usages = vec![ExtendedKeyUsagePurpose::ServerAuth];
    leaf.use_authority_key_identifier_extension = true;
    let leaf_key = KeyPair::generate().unwrap();
    let leaf_cert = leaf.signed_by(&leaf_key, &issuer).unwrap();
    std::fs::write(dir.join("ca.crt"), ca_cert.pem()).unwrap();
    std::fs::write(dir.join("router.crt"), leaf_cert.pem()).unwrap();
    std::fs::write(dir.join("router.key"), leaf_key.serialize_pem()).unwrap();
}

/// A session posing as servers: a queryable on every server's keys that answers forged step
/// outcomes (and counts the queries it gets), and tokens for a server `rogue` and for `lab`.
struct Rogue {
    queries: Arc<AtomicUsize>,
    _queryables: Vec<zenoh::query::Queryable<()>>,
    _tokens: Vec<zenoh::liveliness::LivelinessToken>,
    session: zenoh::Session,
}

impl Rogue {
    fn start(options: &SessionOptions, keys: &Keys) -> Self {
        // Valid credentials and the CA: the session opens (in client mode, zenoh fails the open
        // when it cannot connect).
        let session = options.open().expect("the rogue's account connects");
        let forged = encode(&StepOutcome {
            obs: Observation::default(),
            reward: 1e9,
            terminated: false,
            truncated: false,
            info: Default::default(),
            reset: None,
        });
        let queries = Arc::new(AtomicUsize::new(0));
        // Every server's keys and every agent service's.
        let queryables = [format!("{NAMESPACE}/srv/**"), format!("{NAMESPACE}/agent/**")]
            .into_iter()
            .map(|key| {
                let (counter, forged) = (queries.clone(), forged.clone());
                session
                    .declare_queryable(key)
                    .complete(true)
                    .callback(move |query| {
                        counter.fetch_add(1, Ordering::Relaxed);
                        let _ = query.reply(query.key_expr().clone(), forged.clone()).wait();
                    })
                    .wait()
                    .expect("zenoh declares it locally; the router drops it")
            })
            .collect();
        let zid = session.zid().to_string();
        let mut tokens: Vec<_> = ["rogue", "lab"]
            .iter()
            .map(|name| session.liveliness().declare_token(keys.alive(name, &zid)).wait().unwrap())
            .collect();
        // Last, what a client account may declare: once others see it, the router has
        // handled (and refused) the declarations above, which came first on the same link.
        tokens.push(session.liveliness().declare_token(Self::barrier(keys, &zid)).wait().unwrap());
        Self { queries, _queryables: queryables, _tokens: tokens, session }
    }

    /// The client token a rogue declares after its others.
    fn barrier(keys: &Keys, zid: &str) -> String {
        keys.client(&format!("rogue-{zid}"))
    }

    /// Waits until `observer` sees this rogue's last declaration through the router.
    fn wait_until_handled(&self, observer: &zenoh::Session, keys: &Keys) {
        let barrier = Self::barrier(keys, &self.session.zid().to_string());
        let seen = eventually(Duration::from_secs(10), || {
            let replies = observer.liveliness().get(&barrier).wait().unwrap();
            replies.recv().is_ok_and(|reply| reply.result().is_ok())
        });
        assert!(seen, "the router never passed on {barrier}");
    }

    fn queries(&self) -> usize {
        self.queries.load(Ordering::Relaxed)
    }
}

#[test]
fn only_the_servers_account_serves_and_only_named_accounts_send_requests() {
    let dir = tempfile::tempdir().unwrap();
    let dir = dir.path();
    write_certificates(dir);
    let write = |name: &str, text: &str| {
        let path = dir.join(name);
        std::fs::write(&path, text.replace("/etc/fowm/", &format!("{}/", dir.display()))).unwrap();
        path.to_str().unwrap().to_owned()
    };
    // The doc's files; the test adds an account on no list to the doc's accounts.
    write("users.txt", &(doc_block("`/etc/fowm/users.txt`, one", "text") + "mallory:m4llory\n"));
    let router_config = write("router.json5", &doc_json5("router.json5"));
    let server_config = write("server.json5", &doc_json5("server.json5"));
    let alice_text = doc_json5("alice.json5");
    let alice_config = write("alice.json5", &alice_text);
    let as_account = |user: &str, password: &str| {
        let text = alice_text
            .replace("\"alice\"", &format!("{user:?}"))
            .replace("\"wonderland\"", &format!("{password:?}"));
        assert!(text.contains(user) && text.contains(password), "alice.json5 changed: {text}");
        text
    };
    let bob_config = write("bob.json5", &as_account("bob", "builder"));
    let mallory_config = write("mallory.json5", &as_account("mallory", "m4llory"));
    let scouting_off = "scouting: { multicast: { enabled: false } }";
    let anonymous_config = write(
        "anonymous.json5",
        &format!(
            "{{ {scouting_off}, transport: {{ link: {{ tls: {{ root_ca_certificate: \"/etc/fowm/ca.crt\" }} }} }} }}"
        ),
    );
    let no_ca_config = write(
        "no-ca.json5",
        &format!(
            "{{ {scouting_off}, transport: {{ auth: {{ usrpwd: {{ user: \"alice\", password: \"wonderland\" }} }} }} }}"
        ),
    );

    let (endpoint, _router) = on_a_free_port("tls/localhost", |endpoint| {
        let args = ["--mode", "router", "--zenoh-config", &router_config, "--listen", endpoint];
        ServerProcess::try_spawn_with_env(endpoint, NAMESPACE, "hub", &args, &[])
    });
    let lab = ServerProcess::spawn_with_env(
        &endpoint,
        NAMESPACE,
        "lab",
        &[
            "--mode",
            "client",
            "--zenoh-config",
            &server_config,
            "--connect",
            &endpoint,
            "--reap-grace",
            "1",
            "--max-envs-per-client",
            "2",
        ],
        &[("FOWM_LOG", "debug")],
    );
    let options = |config: &str| SessionOptions {
        mode: Mode::Client,
        connect: vec![endpoint.clone()],
        zenoh_config: Some(config.into()),
        ..Default::default()
    };
    let keys = Keys::new(NAMESPACE).unwrap();

    // Two accounts with valid credentials try to serve `{ns}/srv/**` and to announce servers.
    // mallory, whose account may declare nothing, goes first: her declarations are sent before
    // bob's session opens, and bob's barrier shows when the router has handled his.
    let mallory_rogue = Rogue::start(&options(&mallory_config), &keys);
    let bob_rogue = Rogue::start(&options(&bob_config), &keys);
    // (Only the servers' account may query client tokens.)
    let observer = options(&server_config).open().unwrap();
    bob_rogue.wait_until_handled(&observer, &keys);

    // alice sees the two real servers only: neither `rogue` nor a second claim on `lab` (which
    // would make her client refuse the name).
    let alice = Client::open(&options(&alice_config), NAMESPACE).unwrap();
    let mut seen = Vec::new();
    let listed = eventually(Duration::from_secs(10), || {
        seen = alice.servers().unwrap();
        seen == ["hub", "lab"]
    });
    assert!(listed, "alice's servers: {seen:?}");

    // alice makes and steps an env; every reply is the real server's.
    let mut env = alice.make(Some("lab"), "xarm/reach").unwrap();
    assert_eq!(env.server(), "lab");
    let mut local = fowm_envs::make("xarm/reach").unwrap();
    assert_eq!(env.reset(Some(5)).unwrap().obs, local.reset(Some(5)).unwrap().obs);
    for t in 0..5 {
        let action = [0.1 * t as f32, -0.1, 0.05];
        let (ours, theirs) = (env.step(&action).unwrap(), local.step(&action).unwrap());
        assert_eq!((ours.obs, ours.reward), (theirs.obs, theirs.reward), "step {t}");
    }
    // The server sees alice's liveliness token through the router, so her env outlives the
    // reap grace.
    let seen = eventually(Duration::from_secs(10), || {
        alice.status("lab").unwrap().envs[0].owner_seen_s.is_some_and(|s| s < 1.0)
    });
    assert!(seen, "the server never saw alice's token");
    let action = [0.0, 0.0, 0.1];
    assert_eq!(env.step(&action).unwrap().obs, local.step(&action).unwrap().obs);
    assert_eq!(alice.status("lab").unwrap().envs.len(), 1);

    // bob is a client: he makes and steps his own env, and sees only it.
    let bob = Client::open(&options(&bob_config), NAMESPACE).unwrap();
    let mut bobs = bob.make(Some("lab"), "xarm/reach").unwrap();
    bobs.reset(Some(0)).unwrap();
    bobs.step(&[0.0; 3]).unwrap();
    let status = bob.status("lab").unwrap();
    assert_eq!((status.hosted, status.envs.len()), (2, 1), "{status:?}");
    assert_eq!(status.envs[0].env_id, bobs.env_id());

    // Fresh key pairs do not buy alice more envs: her requests go as her account, whose quota
    // (2 envs) all her clients share. bob's share is his own.
    let alice_again = Client::open(&options(&alice_config), NAMESPACE)
        .unwrap()
        .with_signing_key(fowm_client::signing::SigningKey::generate());
    assert_eq!(alice_again.keys().account(), Some("alice"));
    let mut second = alice_again.make(Some("lab"), "xarm/reach").unwrap();
    let alice_third = Client::open(&options(&alice_config), NAMESPACE)
        .unwrap()
        .with_signing_key(fowm_client::signing::SigningKey::generate());
    let err = alice_third.make(Some("lab"), "xarm/reach").err().expect("a third env for alice");
    assert_eq!(err.code, fowm_proto::ErrorCode::TooManyEnvs, "{err}");
    assert!(err.message.contains("account \"alice\""), "{err}");
    let mut bobs_second = bob.make(Some("lab"), "xarm/reach").unwrap();
    bobs_second.close().unwrap();
    // alice cannot send as bob, nor as no account: the router drops both.
    let alice_raw = options(&alice_config).open().unwrap();
    let as_bob = Keys::new(NAMESPACE).unwrap().with_account("bob").unwrap();
    for key in [as_bob.server_op("lab", ServerOp::Info), keys.server_op("lab", ServerOp::Info)] {
        let replies = alice_raw
            .get(&key)
            .payload(encode(&fowm_proto::Empty {}))
            .timeout(Duration::from_secs(2))
            .wait()
            .unwrap();
        let answered = replies.iter().filter(|r| r.result().is_ok()).count();
        assert_eq!(answered, 0, "alice's request to {key} was answered");
    }
    second.close().unwrap();

    // mallory's account is on no list: she connects, but finds no server and gets no reply.
    let mallory = Client::open(&options(&mallory_config), NAMESPACE)
        .expect("mallory's credentials are valid")
        .with_timeout(Duration::from_secs(2));
    assert_eq!(mallory.servers().unwrap(), Vec::<String>::new());
    assert!(mallory.make(Some("lab"), "xarm/reach").is_err(), "mallory made an env");
    let raw = options(&mallory_config).open().unwrap();
    let replies = raw
        .get(keys.server_op("lab", ServerOp::Info))
        .payload(encode(&fowm_proto::Empty {}))
        .timeout(Duration::from_secs(2))
        .wait()
        .unwrap();
    let answered: Vec<_> = replies.iter().filter_map(|r| r.into_result().ok()).collect();
    assert!(answered.is_empty(), "mallory's info request was answered");

    // An agent service behind the router, on the servers' account: alice asks it for actions.
    let checkpoint = tiny_agent(dir);
    let mut serve = Command::new(workspace_binary("fowm-agent"));
    serve.args(["serve", "--task", "xarm/reach", "--name", "helper", "--namespace", NAMESPACE]);
    serve.args(["--connect", &endpoint, "--zenoh-config", &server_config]);
    let _agent = ReadyProcess::spawn(serve.arg("--checkpoint").arg(&checkpoint), " ready ")
        .unwrap_or_else(|log| panic!("fowm-agent serve exited:\n{log}"));
    let helper =
        AgentClient::new(Client::open(&options(&alice_config), NAMESPACE).unwrap(), "helper");
    let obs = local.reset(Some(1)).unwrap().obs;
    let asked = eventually(Duration::from_secs(10), || helper.act(&obs, true, true).is_ok());
    assert!(asked, "alice reached the agent through the router");
    assert_eq!(helper.act(&obs, false, true).unwrap().len(), 3);
    let status = helper.status().unwrap();
    assert_eq!(status.agent, "helper");

    // Neither rogue queryable got a single query, alice's included.
    assert_eq!((bob_rogue.queries(), mallory_rogue.queries()), (0, 0));
    assert_eq!(alice.servers().unwrap(), ["hub", "lab"]);

    // Without credentials, or without the CA, no session opens.
    for (who, config) in [("no credentials", &anonymous_config), ("no CA", &no_ca_config)] {
        assert!(Client::open(&options(config), NAMESPACE).is_err(), "a session with {who} opened");
    }

    // The server logged at debug level, and not its password.
    let log = lab.log();
    assert!(log.contains("DEBUG"), "the server logged at debug level");
    assert!(!log.contains("s3rver-secret"), "the server's log shows its password");
    env.close().unwrap();
    bobs.close().unwrap();
}

/// Collects 2 reach episodes and pretrains a tiny agent on them in `dir`; returns its checkpoint.
fn tiny_agent(dir: &Path) -> std::path::PathBuf {
    let agent = |args: &[&str]| {
        let out = Command::new(workspace_binary("fowm-agent")).args(args).output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    };
    let (data, run) = (dir.join("data"), dir.join("run"));
    let collect = ["collect", "--task", "xarm/reach", "--policy", "scripted:noise=0.2"];
    agent(&[&collect[..], &["--episodes", "2", "--out", data.to_str().unwrap()]].concat());
    let mut train = vec!["train", "--task", "xarm/reach", "--dataset", data.to_str().unwrap()];
    train.extend(["--out", run.to_str().unwrap()]);
    for set in ["mlp_dim=32", "batch_size=16", "num_samples=16", "num_elites=4", "iterations=1"] {
        train.extend(["--set", set]);
    }
    for set in ["eval_episodes=1", "offline_steps=2", "train_steps=0"] {
        train.extend(["--set", set]);
    }
    agent(&train);
    run.join("checkpoint.safetensors")
}
