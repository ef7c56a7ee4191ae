//! Scores people can trust: route-bootstrap intervals in every table and file, paired
//! comparisons in `report`, and repeats of non-deterministic policies.

use std::collections::BTreeMap;

use serde_json::Value;
use tempfile::tempdir;

use crate::bench::{bench, identity, ok, results, uavnav, write_policy};
use crate::build_tiny;

/// Flies to the end point, or away from it, by a coin its reset's seed throws.
const COIN: &str = r#"
import json, math, random, sys
for line in sys.stdin:
    m = json.loads(line)
    if m["type"] == "reset":
        away = random.Random(m["seed"]).random() < 0.5
        end = m["end"]
        print(json.dumps({"type": "ready"}), flush=True)
    elif m["type"] == "step":
        x, y = m["frames"][-1]["position_dr"]
        heading = math.degrees(math.atan2(end[1] - y, end[0] - x))
        print(json.dumps({"heading_deg": heading + (180.0 if away else 0.0)}), flush=True)
    else:
        break
"#;

#[test]
fn repeats_fly_the_same_conditions_with_new_policy_seeds_and_report_their_spread() {
    let dir = tempdir().unwrap();
    let (dataset, _) = build_tiny(dir.path(), "d");
    let script = write_policy(dir.path(), "coin.py", COIN);
    let model = format!("process:python3 {}", script.display());
    let out = dir.path().join("coin");
    let text = ok(bench(&dataset, &model, &out, &["--repeats", "4"]));
    assert!(text.contains("Spread over repeats"), "{text}");
    let run = results(&out);
    assert_eq!(run["scenario"]["repeats"], 4);
    let flights = run["flights"].as_array().unwrap();
    assert_eq!(flights.len(), 36);
    let ids: Vec<u64> = flights.iter().map(|f| f["flight_id"].as_u64().unwrap()).collect();
    assert_eq!(ids, (0..36).collect::<Vec<u64>>());
    // Every repeat of a flight starts from the same jittered point with the same effect.
    for (i, f) in flights.iter().enumerate() {
        let first = &flights[i % 9];
        assert_eq!(f["repeat"].as_u64().unwrap_or(0), (i / 9) as u64);
        assert_eq!(f["track_true"][0], first["track_true"][0], "flight {i}");
        assert_eq!(f["effect"], first["effect"], "flight {i}");
    }
    // The coin lands differently across repeats, so the rate spreads; the summary says how much.
    let ideal = &run["summary"]["ideal"];
    let spread = &ideal["repeats"];
    assert_eq!(spread["repeats"], 4);
    assert!(spread["sr25"]["sd"].as_f64().unwrap() > 0.0, "{spread}");
    assert!(spread["sr25"]["min"].as_f64().unwrap() < spread["sr25"]["max"].as_f64().unwrap());
    let csv = std::fs::read_to_string(out.join("summary.csv")).unwrap();
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    let row: Vec<&str> = csv.lines().nth(1).unwrap().split(',').collect();
    let column = |name: &str| row[header.iter().position(|h| *h == name).unwrap()];
    assert_eq!(column("repeats"), "4");
    assert!(column("sr25_repeat_sd").parse::<f64>().unwrap() > 0.0, "{csv}");

    // The same seed gives the same flights again; a deterministic policy has no spread.
    let again = dir.path().join("again");
    ok(bench(&dataset, &model, &again, &["--repeats", "4"]));
    assert_eq!(identity(results(&out)), identity(results(&again)));
    let dr = dir.path().join("dr");
    ok(bench(&dataset, "dead-reckoning", &dr, &["--repeats", "2"]));
    let dr = results(&dr);
    let tracks: Vec<&Value> = dr["flights"].as_array().unwrap().iter().map(|f| &f["track_true"]).collect();
    assert_eq!(tracks[..9], tracks[9..]);
    assert_eq!(dr["summary"]["ideal"]["repeats"]["sr25"]["sd"], 0.0);
}

/// Flies due east, whatever it sees.
const EAST: &str = r#"
import json, sys
for line in sys.stdin:
    m = json.loads(line)
    if m["type"] == "reset":
        print(json.dumps({"type": "ready"}), flush=True)
    elif m["type"] == "step":
        print(json.dumps({"heading_deg": 0.0}), flush=True)
    else:
        break
"#;

#[test]
fn rates_carry_route_bootstrap_intervals_and_report_compares_runs_paired_by_flight() {
    let dir = tempdir().unwrap();
    let (dataset, _) = build_tiny(dir.path(), "d");
    let oracle = dir.path().join("oracle");
    ok(bench(&dataset, "oracle", &oracle, &[]));
    let script = write_policy(dir.path(), "east.py", EAST);
    let east = dir.path().join("east");
    ok(bench(&dataset, &format!("process:python3 {}", script.display()), &east, &[]));

    // Every rate of results.json has its interval, and the interval holds the rate.
    let run = results(&east);
    let summary = &run["summary"];
    for set in std::iter::once(&summary["ideal"]).chain(std::iter::once(&summary["disturbed"])) {
        for (rate, ci) in [("sr25", "sr25_ci"), ("sr50", "sr50_ci")] {
            let r = set["metrics"][rate].as_f64().unwrap();
            let (lo, hi) = (set[ci]["lo"].as_f64().unwrap(), set[ci]["hi"].as_f64().unwrap());
            assert!(lo <= r && r <= hi && lo < hi, "{rate} {r} [{lo}, {hi}]");
        }
        assert!(set["routes"].as_u64().unwrap() >= 1);
    }
    // The oracle arrives every time: its interval is the exact bound over the routes.
    let oracle_ideal = &results(&oracle)["summary"]["ideal"];
    let routes = oracle_ideal["routes"].as_f64().unwrap();
    let lo = oracle_ideal["sr25_ci"]["lo"].as_f64().unwrap();
    assert!((lo - 0.025f64.powf(1.0 / routes)).abs() < 1e-9, "{oracle_ideal}");
    let table = std::fs::read_to_string(east.join("table.md")).unwrap();
    assert!(table.contains("Rates in brackets: 95 % interval"), "{table}");
    let csv = std::fs::read_to_string(east.join("summary.csv")).unwrap();
    assert!(csv.lines().next().unwrap().contains("sr25_lo,sr25_hi,sr50_lo,sr50_hi"), "{csv}");

    // report: the pair is compared on the same flights, ideal and disturbed, SR@25 and SR@50.
    let out = dir.path().join("report");
    let text = ok(uavnav().arg("report").arg(&oracle).arg(&east).arg("--out").arg(&out).output().unwrap());
    assert!(text.contains("Paired differences"), "{text}");
    let rows = std::fs::read_to_string(out.join("comparisons.csv")).unwrap();
    let lines: Vec<&str> = rows.lines().collect();
    assert_eq!(lines.len(), 5, "{rows}");
    let header: Vec<&str> = lines[0].split(',').collect();
    let first: BTreeMap<&str, &str> = header.iter().copied().zip(lines[1].split(',')).collect();
    assert_eq!((first["a"], first["set"], first["rate"]), ("oracle", "w/o", "SR@25"));
    let oracle_rate = results(&oracle)["summary"]["ideal"]["metrics"]["sr25"].as_f64().unwrap();
    let east_rate = summary["ideal"]["metrics"]["sr25"].as_f64().unwrap();
    let difference: f64 = first["difference"].parse().unwrap();
    assert!((difference - (oracle_rate - east_rate)).abs() < 1e-6, "{rows}");
    let (lo, hi): (f64, f64) = (first["ci_lo"].parse().unwrap(), first["ci_hi"].parse().unwrap());
    assert!(lo <= difference && difference <= hi && difference > 0.0, "{rows}");
    assert!(first["p_holm"].parse::<f64>().unwrap() >= first["p"].parse::<f64>().unwrap());
    assert!(std::fs::read_to_string(out.join("table.md")).unwrap().contains("| oracle | process:"));

    // Runs of other flights are not paired, and the report says why.
    let seeded = dir.path().join("seeded");
    ok(bench(&dataset, "oracle", &seeded, &["--seed", "99"]));
    let text = ok(uavnav().arg("report").arg(&east).arg(&seeded).output().unwrap());
    assert!(text.contains("not compared:") && text.contains("different scenarios"), "{text}");
}
