//! The topics of a bag and what their schemas make them; picking the scan and pose topics
//! (the only candidate, or the one named, with the candidates listed when that fails).

use super::mcap::{Channel, McapReader, Record, Schema};
use super::messages::MessageKind;
use crate::error::{Error, Result};
use std::collections::BTreeMap;
use std::path::Path;

/// A channel with what its schema makes it.
#[derive(Clone, Debug)]
pub struct Topic {
    pub channel: Channel,
    pub schema: String,
    pub kind: Option<MessageKind>,
}

pub fn topics(
    channels: &BTreeMap<u16, Channel>,
    schemas: &BTreeMap<u16, Schema>,
) -> BTreeMap<u16, Topic> {
    channels
        .iter()
        .map(|(&id, c)| {
            let schema = schemas
                .get(&c.schema_id)
                .map(|s| s.name.clone())
                .unwrap_or_default();
            let kind = MessageKind::from_schema(&schema);
            let topic = Topic {
                channel: c.clone(),
                schema,
                kind,
            };
            (id, topic)
        })
        .collect()
}

/// The topics of the bag `reader` reads: from its summary, or from a pass over the data when
/// it has none. Leaves `reader` where it was, with its summary's chunk index loaded.
pub fn bag_topics(reader: &mut McapReader, bag: &Path) -> Result<BTreeMap<u16, Topic>> {
    match reader.read_summary()? {
        Some(s) => Ok(topics(&s.channels, &s.schemas)),
        None => discover(bag),
    }
}

/// Schemas and channels of a bag without a summary, from a pass over its data.
fn discover(bag: &Path) -> Result<BTreeMap<u16, Topic>> {
    let mut reader = McapReader::open(bag)?;
    let (mut channels, mut schemas) = (BTreeMap::new(), BTreeMap::new());
    while let Some(record) = reader.next_record()? {
        match record {
            Record::Schema(s) => {
                schemas.insert(s.id, s);
            }
            Record::Channel(c) => {
                channels.insert(c.id, c);
            }
            Record::Message(_) => {}
        }
    }
    Ok(topics(&channels, &schemas))
}

/// Picks the topic named `wanted`, or the only candidate; the error lists the candidates.
pub fn choose(
    bag: &Path,
    topics: &BTreeMap<u16, Topic>,
    wanted: Option<&str>,
    what: &str,
    option: &str,
    fits: impl Fn(&Topic) -> bool,
) -> Result<Topic> {
    let candidates: Vec<&Topic> = topics.values().filter(|t| fits(t)).collect();
    let names = |ts: &[&Topic]| {
        ts.iter()
            .map(|t| format!("{} ({})", t.channel.topic, t.schema))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let topic = match wanted {
        Some(name) => {
            let Some(t) = topics.values().find(|t| t.channel.topic == name) else {
                let all: Vec<&Topic> = topics.values().collect();
                return Err(Error::format(
                    bag,
                    format!("no topic `{name}` (topics: {})", names(&all)),
                ));
            };
            if !fits(t) {
                return Err(Error::format(
                    bag,
                    format!(
                        "topic `{name}` has schema `{}`, not {what}",
                        if t.schema.is_empty() {
                            "none"
                        } else {
                            &t.schema
                        }
                    ),
                ));
            }
            t
        }
        None => match candidates.as_slice() {
            [one] => one,
            [] => {
                let all: Vec<&Topic> = topics.values().collect();
                return Err(Error::format(
                    bag,
                    format!("no {what} topic (topics: {})", names(&all)),
                ));
            }
            many => {
                return Err(Error::format(
                    bag,
                    format!(
                        "{} {what} topics, pick one with {option}: {}",
                        many.len(),
                        names(many)
                    ),
                ))
            }
        },
    };
    if topic.channel.message_encoding != "cdr" {
        return Err(Error::format(
            bag,
            format!(
                "topic `{}` is encoded as `{}`; ROS 2 messages are `cdr`",
                topic.channel.topic, topic.channel.message_encoding
            ),
        ));
    }
    Ok(topic.clone())
}

/// The PointCloud2 topic of a bag: `wanted`, or the only one.
pub fn cloud_topic(
    bag: &Path,
    topics: &BTreeMap<u16, Topic>,
    wanted: Option<&str>,
) -> Result<Topic> {
    choose(
        bag,
        topics,
        wanted,
        "sensor_msgs/msg/PointCloud2",
        "--cloud-topic",
        |t| t.kind == Some(MessageKind::PointCloud2),
    )
}
