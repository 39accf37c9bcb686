//! `ptpdata mcap info|records` on the real MCAP files of ../shared/testdata.

use crate::util::*;

#[test]
fn mcap_info_and_records() {
    let bag = testdata("mcap/rosbag2/cdr_test/cdr_test_0.mcap");
    let o = ptpdata(&[
        "mcap".as_ref(),
        "info".as_ref(),
        bag.as_os_str(),
        "--json".as_ref(),
    ])
    .ok();
    let j: serde_json::Value = serde_json::from_str(&o.stdout).unwrap();
    assert_eq!(j["profile"], "ros2");
    let topics: Vec<&str> = j["channels"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["schema"].as_str().unwrap_or(""))
        .collect();
    assert!(
        topics.contains(&"test_msgs/msg/Arrays") && topics.contains(&"test_msgs/msg/BasicTypes"),
        "{topics:?}"
    );
    let human = ptpdata(&["mcap".as_ref(), "info".as_ref(), bag.as_os_str()]).ok();
    assert!(
        human.stdout.contains("test_msgs/msg/BasicTypes (ros2msg)"),
        "{}",
        human.stdout
    );

    let conf = testdata("mcap/conformance/TenMessages/TenMessages-ch-chx-mx-st-sum.mcap");
    let o = ptpdata(&["mcap".as_ref(), "records".as_ref(), conf.as_os_str()]).ok();
    let got: serde_json::Value = serde_json::from_str(&o.stdout).unwrap();
    let want: serde_json::Value =
        serde_json::from_slice(&std::fs::read(conf.with_extension("json")).unwrap()).unwrap();
    assert_eq!(got["records"], want["records"]);

    let bad = testdata("mcap/crate/chunk_not_closed.mcap");
    let o = ptpdata(&["mcap".as_ref(), "info".as_ref(), bad.as_os_str()]);
    assert_eq!(o.code, 2);
    assert!(
        o.stderr
            .contains("chunk_not_closed.mcap: not a readable MCAP file"),
        "{}",
        o.stderr
    );
}
