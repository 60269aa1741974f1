//! The compose deployment's zenoh access control and authentication, tested with the very
//! router configuration it ships (docker/zenoh/router.json5 and credentials.txt), on a router in
//! this test process (the same zenoh as zenohd), on loopback. Roles join as they do in
//! production, through `latentdrive_common::net` with a user and password.

mod support;

use latentdrive_common::config::{NetConfig, NetMode};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use support::{free_port, repo_root};
use zenoh::Wait;

fn router(endpoint: &str) -> zenoh::Session {
    let root = repo_root();
    let mut c = zenoh::Config::from_file(root.join("docker/zenoh/router.json5"))
        .expect("docker/zenoh/router.json5 parses as a zenoh configuration");
    c.insert_json5("listen/endpoints", &format!(r#"["{endpoint}"]"#))
        .unwrap();
    let dict = root.join("docker/zenoh/credentials.txt");
    c.insert_json5(
        "transport/auth/usrpwd/dictionary_file",
        &format!("{:?}", dict.display().to_string()),
    )
    .unwrap();
    // The REST plugin is zenohd's; this router is a plain zenoh session.
    c.insert_json5("plugins_loading/enabled", "false").unwrap();
    zenoh::open(c).wait().expect("router starts")
}

/// The password of `user` in the shipped credentials file.
fn password(user: &str) -> String {
    let text = std::fs::read_to_string(repo_root().join("docker/zenoh/credentials.txt")).unwrap();
    text.lines()
        .find_map(|l| l.strip_prefix(&format!("{user}:")))
        .unwrap_or_else(|| panic!("no user {user} in credentials.txt"))
        .to_string()
}

fn client(
    endpoint: &str,
    user: &str,
    password: &str,
) -> Result<zenoh::Session, latentdrive_common::net::NetError> {
    let net = NetConfig {
        mode: NetMode::Client,
        connect: vec![endpoint.to_string()],
        user: user.to_string(),
        password: password.to_string(),
        ..NetConfig::default()
    };
    // Fail fast instead of waiting for the router forever, as roles do.
    latentdrive_common::net::open_within(&net, Duration::from_secs(3))
}

type Seen = Arc<Mutex<Vec<(String, Vec<u8>)>>>;

fn wait_until(timeout: Duration, mut cond: impl FnMut() -> bool) -> bool {
    let deadline = Instant::now() + timeout;
    while Instant::now() < deadline {
        if cond() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    false
}

#[test]
fn only_the_learner_publishes_weights_only_actors_publish_transitions_strangers_are_refused() {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let _router = router(&endpoint);

    // Without credentials, or with a wrong password, no session opens.
    assert!(
        client(&endpoint, "", "").is_err(),
        "a client without credentials was let in"
    );
    assert!(
        client(&endpoint, "actor", "not-the-password").is_err(),
        "a client with a wrong password was let in"
    );

    let learner = client(&endpoint, "learner", &password("learner")).expect("learner joins");
    let actor = client(&endpoint, "actor", &password("actor")).expect("actor joins");
    let replay = client(&endpoint, "replay", &password("replay")).expect("replay joins");
    let monitor = client(&endpoint, "monitor", &password("monitor")).expect("monitor joins");

    // The replay service and a second observer listen to everything of the run (not the
    // publishers themselves: a session delivers its own puts to its own subscribers locally).
    let observer = client(&endpoint, "replay", &password("replay")).expect("observer joins");
    let seen_by = |s: &zenoh::Session| {
        let seen: Seen = Arc::default();
        let sink = seen.clone();
        let sub = s
            .declare_subscriber("latentdrive/acl/**")
            .callback(move |sample| {
                sink.lock().unwrap().push((
                    sample.key_expr().as_str().to_string(),
                    sample.payload().to_bytes().to_vec(),
                ));
            })
            .wait()
            .unwrap();
        (seen, sub)
    };
    let (at_replay, _s1) = seen_by(&replay);
    let (at_observer, _s2) = seen_by(&observer);
    std::thread::sleep(Duration::from_millis(500));

    let put = |s: &zenoh::Session, key: &str, body: &str| {
        s.put(key, body.as_bytes().to_vec()).wait().unwrap();
    };
    // Refused: an actor's weights, the learner's transitions, the monitor's anything.
    put(&actor, "latentdrive/acl/weights", "forged-by-actor");
    put(
        &learner,
        "latentdrive/acl/transitions/0",
        "forged-by-learner",
    );
    put(
        &monitor,
        "latentdrive/acl/transitions/0",
        "forged-by-monitor",
    );
    put(
        &monitor,
        "latentdrive/acl/status/actor/0",
        "forged-by-monitor",
    );
    // Allowed: the learner's weights, an actor's transitions and status.
    put(&learner, "latentdrive/acl/weights", "from-learner");
    put(&actor, "latentdrive/acl/transitions/0", "from-actor");
    put(
        &actor,
        "latentdrive/acl/status/actor/0",
        "status-from-actor",
    );

    let has = |seen: &Seen, body: &str| {
        seen.lock()
            .unwrap()
            .iter()
            .any(|(_, b)| b.as_slice() == body.as_bytes())
    };
    for seen in [&at_replay, &at_observer] {
        assert!(
            wait_until(Duration::from_secs(5), || has(seen, "from-learner")
                && has(seen, "from-actor")
                && has(seen, "status-from-actor")),
            "allowed messages did not arrive: {:?}",
            seen.lock().unwrap()
        );
    }
    // Give refused messages every chance to arrive, then check they did not.
    std::thread::sleep(Duration::from_millis(500));
    for (who, seen) in [("replay", &at_replay), ("observer", &at_observer)] {
        let got: Vec<(String, String)> = seen
            .lock()
            .unwrap()
            .iter()
            .map(|(k, b)| (k.clone(), String::from_utf8_lossy(b).to_string()))
            .collect();
        assert!(
            !got.iter().any(|(_, b)| b.starts_with("forged")),
            "a refused publisher got through to {who}: {got:?}"
        );
        assert_eq!(got.len(), 3, "{got:?}");
    }

    // Only the learner answers weights queries: an actor's forged answer is dropped.
    let _forged = actor
        .declare_queryable("latentdrive/acl/weights")
        .callback(|q| {
            let _ = q
                .reply("latentdrive/acl/weights", b"forged-reply".to_vec())
                .wait();
        })
        .wait()
        .unwrap();
    let _real = learner
        .declare_queryable("latentdrive/acl/weights")
        .callback(|q| {
            let _ = q
                .reply("latentdrive/acl/weights", b"learner-reply".to_vec())
                .wait();
        })
        .wait()
        .unwrap();
    std::thread::sleep(Duration::from_millis(500));
    let replies = replay
        .get("latentdrive/acl/weights")
        .timeout(Duration::from_secs(2))
        .wait()
        .unwrap();
    let mut answers = Vec::new();
    while let Ok(Some(r)) = replies.recv_timeout(Duration::from_secs(3)) {
        if let Ok(s) = r.into_result() {
            answers.push(String::from_utf8_lossy(&s.payload().to_bytes()).to_string());
        }
    }
    assert_eq!(answers, vec!["learner-reply".to_string()]);
}
