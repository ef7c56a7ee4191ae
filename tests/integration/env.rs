//! The one-action-per-call environment (`sim::env`, the Python package's core) against
//! `bench`: the oracle's answers given through it fly bench's oracle flights, and bad actions
//! and options are refused without disturbing a flight.

use std::sync::Arc;

use uavnav::adapter::Answer;
use uavnav::geo::MapPoint;
use uavnav::sim::env::{Env, EnvError, EnvOptions, EnvShared};

use crate::bench::{bench, ok, results};
use crate::{build_tiny, fixture};

fn options(dataset: &std::path::Path) -> EnvOptions {
    EnvOptions::new(dataset, fixture("tiny_scenario.toml").display().to_string())
}

#[test]
fn the_oracles_answers_through_the_environment_fly_benchs_oracle_flights() {
    let dir = tempfile::tempdir().unwrap();
    let (dataset, _) = build_tiny(dir.path(), "d");
    let out = dir.path().join("oracle");
    ok(bench(&dataset, "oracle", &out, &["--threads", "2"]));
    let flown = results(&out)["flights"].as_array().unwrap().clone();
    assert!(flown.len() >= 4);

    // Two environments sharing one world, as a vector environment's: each takes every other
    // flight in turn.
    let shared = Arc::new(EnvShared::open(&options(&dataset)).unwrap());
    let mut envs = [Env::new(Arc::clone(&shared), 0, 2), Env::new(Arc::clone(&shared), 1, 2)];
    let mut ours = Vec::new();
    for turn in 0..flown.len() {
        let env = &mut envs[turn % 2];
        env.reset(None, None).unwrap();
        let mut rewards = 0.0;
        loop {
            let position = env.flight().unwrap().0.position();
            let step = env.step(Answer::Position { position }).unwrap();
            rewards += step.reward;
            if step.terminated || step.truncated {
                assert_eq!(
                    step.terminated,
                    env.finished().unwrap().termination == uavnav::metrics::Termination::Arrived
                );
                break;
            }
        }
        let record = serde_json::to_value(env.finished().unwrap()).unwrap();
        // The progress reward sums to about the route length in steps, plus the bonus.
        assert!(rewards > 0.0, "flight {}: reward {rewards}", record["flight_id"]);
        ours.push(record);
    }
    ours.sort_by_key(|r| r["flight_id"].as_u64());
    for (mine, theirs) in ours.iter().zip(&flown) {
        for key in [
            "flight_id",
            "set",
            "trial",
            "termination",
            "steps",
            "track_true",
            "track_dr",
            "headings_deg",
            "altitudes_m",
        ] {
            assert_eq!(mine[key], theirs[key], "flight {}: {key}", theirs["flight_id"]);
        }
    }

    // A flight asked for by id, with the seed bench used, is that flight again.
    let mut env = Env::new(shared, 0, 1);
    let last = flown.last().unwrap();
    env.reset(
        Some(results(&out)["scenario"]["seed"].as_u64().unwrap()),
        Some(last["flight_id"].as_u64().unwrap() as u32),
    )
    .unwrap();
    let first = env.flight().unwrap().0.position();
    assert_eq!(
        [first.x_m, first.y_m],
        [last["track_true"][0][0].as_f64().unwrap(), last["track_true"][0][1].as_f64().unwrap()]
    );
}

#[test]
fn bad_actions_and_options_are_refused_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    let (dataset, _) = build_tiny(dir.path(), "d");
    let mut bad = options(&dataset);
    bad.set = Some("nope".into());
    let Err(EnvError::Options(reason)) = EnvShared::open(&bad) else { panic!("an unknown set opened") };
    assert!(reason.contains("no set \"nope\""), "{reason}");
    bad.set = None;
    bad.candidates = Some(6);
    assert!(matches!(EnvShared::open(&bad), Err(EnvError::Options(_))));

    let mut env = Env::new(Arc::new(EnvShared::open(&options(&dataset)).unwrap()), 0, 1);
    assert!(matches!(env.step(Answer::Heading { heading_deg: 0.0 }), Err(EnvError::NotStarted(_))));
    assert!(matches!(env.reset(None, Some(9999)), Err(EnvError::Options(_))));
    env.reset(None, None).unwrap();
    let before = env.flight().unwrap().0.record().clone();
    assert!(matches!(env.step(Answer::Heading { heading_deg: f64::NAN }), Err(EnvError::Action(_))));
    let nan = MapPoint::new(f64::NAN, 0.0);
    assert!(matches!(env.step(Answer::Position { position: nan }), Err(EnvError::Action(_))));
    // Refused actions leave the flight as it was.
    assert_eq!(env.flight().unwrap().0.record(), &before);
    env.step(Answer::Heading { heading_deg: 0.0 }).unwrap();
    assert_eq!(env.flight().unwrap().0.steps(), 1);
}
