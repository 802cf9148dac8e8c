//! Malformed, oversized and inconsistent requests to a real `mqmt serve`
//! (its gRPC server and SQLite file, no workers): each is refused with the
//! right code and a reason that says what is wrong, and the server goes on
//! serving and keeps what it had. `docs/reliability.md` lists the table
//! this test prints (`cargo test --test badinput -- --nocapture`).

use mqmt_proto::v1::coordinator_client::CoordinatorClient;
use mqmt_proto::v1::*;
use tonic::Code;
use tonic::transport::Channel;

mod common;

const BIN: &str = env!("CARGO_BIN_EXE_mqmt");
const ROOT: &str = env!("CARGO_MANIFEST_DIR");

fn read(p: &str) -> String {
    std::fs::read_to_string(format!("{ROOT}/{p}")).unwrap()
}

fn home() -> JobSpec {
    JobSpec {
        map_name: "home-21.map".into(),
        map_text: read("maps/home-21.map"),
        tasks_name: "home.ltl".into(),
        tasks_text: read("tasks/home-sequential-train.ltl"),
        config_toml: "steps = 2000\n".into(),
        ..JobSpec::default()
    }
}

/// One bad request: what it is, what it sends, the code it must get and a
/// piece its reason must hold.
struct Case {
    what: &'static str,
    code: Code,
    says: &'static str,
    call: Call,
}

enum Call {
    Submit(Option<Box<JobSpec>>),
    Get(String),
    Watch(String),
    Cancel(String),
    Download(String, u32),
}

fn with(f: impl FnOnce(&mut JobSpec)) -> Call {
    let mut s = home();
    f(&mut s);
    Call::Submit(Some(Box::new(s)))
}

fn cases() -> Vec<Case> {
    let huge_map = {
        let row = format!("X{}X\n", ".".repeat(298));
        let mut m = String::from("K = Kitchen\n");
        m.push_str(&"X".repeat(300));
        m.push('\n');
        m.push_str(&format!("XA{}KX\n", ".".repeat(296)));
        for _ in 0..297 {
            m.push_str(&row);
        }
        m.push_str(&"X".repeat(300));
        m
    };
    vec![
        Case {
            what: "SubmitJob with no spec",
            code: Code::InvalidArgument,
            says: "no spec",
            call: Call::Submit(None),
        },
        Case {
            what: "an empty task list",
            code: Code::InvalidArgument,
            says: "home.ltl",
            call: with(|s| s.tasks_text = "# nothing here\n".into()),
        },
        Case {
            what: "a task with a syntax error",
            code: Code::InvalidArgument,
            says: "home.ltl:2:",
            call: with(|s| s.tasks_text = "# one\nt: F(Kitchen & \n".into()),
        },
        Case {
            what: "an unknown proposition",
            code: Code::InvalidArgument,
            says: "home.ltl:1:6: proposition 'Garage' does not appear on the map home-21.map",
            call: with(|s| s.tasks_text = "t: F Garage\n".into()),
        },
        Case {
            what: "an empty map",
            code: Code::InvalidArgument,
            says: "map_text",
            call: with(|s| s.map_text = String::new()),
        },
        Case {
            what: "a map with a ragged row",
            code: Code::InvalidArgument,
            says: "home-21.map:",
            call: with(|s| s.map_text = "K = Kitchen\nXXXX\nXAKXX\nXXXX\n".into()),
        },
        Case {
            what: "a 300×300 map",
            code: Code::InvalidArgument,
            says: "at most 256",
            call: with(|s| {
                s.map_text = huge_map.clone();
                s.tasks_text = "t: F Kitchen\n".into();
            }),
        },
        Case {
            what: "a 5 MB task text",
            code: Code::InvalidArgument,
            says: "the limit is",
            call: with(|s| s.tasks_text = "# x\n".repeat(1_300_000)),
        },
        Case {
            what: "negative steps in the settings",
            code: Code::InvalidArgument,
            says: "steps",
            call: with(|s| s.config_toml = "steps = -5\n".into()),
        },
        Case {
            what: "zero steps in the settings",
            code: Code::InvalidArgument,
            says: "steps",
            call: with(|s| s.config_toml = "steps = 0\n".into()),
        },
        Case {
            what: "an unknown setting",
            code: Code::InvalidArgument,
            says: "stepz",
            call: with(|s| s.config_toml = "stepz = 10\n".into()),
        },
        Case {
            what: "settings that are not TOML",
            code: Code::InvalidArgument,
            says: "config_toml",
            call: with(|s| s.config_toml = "steps = [\n".into()),
        },
        Case {
            what: "a wrongly typed setting",
            code: Code::InvalidArgument,
            says: "steps",
            call: with(|s| s.config_toml = "steps = \"many\"\n".into()),
        },
        Case {
            what: "100,000 actors",
            code: Code::InvalidArgument,
            says: "actors",
            call: with(|s| s.actors = 100_000),
        },
        Case {
            what: "10,000 rollout hosts",
            code: Code::InvalidArgument,
            says: "rollout",
            call: with(|s| s.rollout_hosts = 10_000),
        },
        Case {
            what: "10,000 rollout hosts of 2 actors",
            code: Code::InvalidArgument,
            says: "rollout_hosts",
            call: with(|s| {
                s.rollout_hosts = 10_000;
                s.actors = 2;
            }),
        },
        Case {
            what: "a name of 1,000 bytes",
            code: Code::InvalidArgument,
            says: "name",
            call: with(|s| s.name = "n".repeat(1000)),
        },
        Case {
            what: "an adaptation map with other propositions",
            code: Code::InvalidArgument,
            says: "propositions",
            call: with(|s| {
                s.adapt_map_text = "K = Kitchen\nXXXX\nXAKX\nXXXX\n".into();
                s.adapt_tasks_text = "t: F Kitchen\n".into();
            }),
        },
        Case {
            what: "adaptation tasks without an adaptation map",
            code: Code::InvalidArgument,
            says: "adapt",
            call: with(|s| s.adapt_tasks_text = "t: F Kitchen\n".into()),
        },
        Case {
            what: "a task the map cannot finish (its room walled off)",
            code: Code::InvalidArgument,
            says: "cannot be finished",
            call: with(|s| {
                s.map_text = "K = Kitchen\nXXXXX\nXA.XK\nXXXXX\n".into();
                s.tasks_text = "t: F Kitchen\n".into();
            }),
        },
        Case {
            what: "GetJob of a path",
            code: Code::InvalidArgument,
            says: "job id",
            call: Call::Get("../../etc/passwd".into()),
        },
        Case {
            what: "GetJob of an empty id",
            code: Code::InvalidArgument,
            says: "job id",
            call: Call::Get(String::new()),
        },
        Case {
            what: "GetJob of a job that does not exist",
            code: Code::NotFound,
            says: "no job",
            call: Call::Get("j-0123456789abcdef".into()),
        },
        Case {
            what: "WatchJob of a path",
            code: Code::InvalidArgument,
            says: "job id",
            call: Call::Watch("/tmp/x".into()),
        },
        Case {
            what: "CancelJob of a 10 KB id",
            code: Code::InvalidArgument,
            says: "job id",
            call: Call::Cancel("j".repeat(10_000)),
        },
        Case {
            what: "DownloadCheckpoint of a path",
            code: Code::InvalidArgument,
            says: "job id",
            call: Call::Download("..".into(), 0),
        },
        Case {
            what: "DownloadCheckpoint of a job with none",
            code: Code::NotFound,
            says: "checkpoint",
            call: Call::Download(String::new(), 0),
        },
        Case {
            what: "DownloadCheckpoint of version 4,000,000,000",
            code: Code::NotFound,
            says: "checkpoint",
            call: Call::Download(String::new(), 4_000_000_000),
        },
    ]
}

async fn answer(c: &mut CoordinatorClient<Channel>, call: &Call, job: &str) -> (Code, String) {
    let id = |s: &String| {
        if s.is_empty() {
            job.to_string()
        } else {
            s.clone()
        }
    };
    let r = match call {
        Call::Submit(spec) => c
            .submit_job(SubmitJobRequest {
                spec: spec.as_deref().cloned(),
            })
            .await
            .map(|_| ()),
        Call::Get(j) => c
            .get_job(GetJobRequest { job_id: j.clone() })
            .await
            .map(|_| ()),
        Call::Watch(j) => c
            .watch_job(WatchJobRequest {
                job_id: j.clone(),
                after_seq: 0,
                history_only: false,
            })
            .await
            .map(|_| ()),
        Call::Cancel(j) => c
            .cancel_job(CancelJobRequest { job_id: j.clone() })
            .await
            .map(|_| ()),
        Call::Download(j, v) => match c
            .download_checkpoint(DownloadCheckpointRequest {
                job_id: id(j),
                version: *v,
            })
            .await
        {
            Ok(s) => s.into_inner().message().await.map(|_| ()),
            Err(e) => Err(e),
        },
    };
    match r {
        Ok(()) => (Code::Ok, String::new()),
        Err(s) => (s.code(), s.message().to_string()),
    }
}

#[test]
fn every_bad_request_is_refused_with_a_reason_and_nothing_is_lost() {
    let serve = common::BareServe::start(BIN, "badinput");
    let url = serve.url.clone();
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let ch = Channel::from_shared(url).unwrap().connect_lazy();
        let mut c = CoordinatorClient::new(ch).max_decoding_message_size(64 << 20);
        // A good job first: it must be there, unchanged, at the end.
        let good = c
            .submit_job(SubmitJobRequest { spec: Some(home()) })
            .await
            .expect("a good job is taken")
            .into_inner();
        let mut table = String::from("| request | answer | reason |\n| --- | --- | --- |\n");
        let mut wrong = Vec::new();
        for case in cases() {
            let (code, msg) = answer(&mut c, &case.call, &good.id).await;
            let shown: String = msg.chars().take(140).collect();
            table.push_str(&format!(
                "| {} | {code:?} | {} |\n",
                case.what,
                shown.replace('|', "\\|").replace('\n', " ")
            ));
            if code != case.code || !msg.contains(case.says) {
                wrong.push(format!(
                    "{}: expected {:?} with {:?}, got {code:?}: {msg}",
                    case.what, case.code, case.says
                ));
            }
        }
        println!("{table}");
        assert!(wrong.is_empty(), "{}", wrong.join("\n"));
        // The server still serves, and holds exactly the good job.
        let after = c
            .get_job(GetJobRequest {
                job_id: good.id.clone(),
            })
            .await
            .expect("the server still serves")
            .into_inner();
        assert_eq!(after.spec, good.spec);
        assert_eq!(after.state(), JobState::Queued);
        let all = c
            .list_jobs(ListJobsRequest { limit: 0 })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(all.jobs.len(), 1, "a refused request left a job behind");
    });
}
