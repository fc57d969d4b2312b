"""trial_recorder: every trial of an experiment into a rosbag2 bag with MCAP storage.

Subscribes with raw=True (serialized CDR, nothing decoded) to the experiment's topics and writes
the bytes straight into the bag with rosbags: a real rosbag2 layout (metadata.yaml plus the .mcap
file) with each topic's QoS profile, readable by `ros2 bag`, Foxglove, PlotJuggler, rosbags and
the mcap libraries. Timestamps are the recorder's clock at receipt (sim time under
use_sim_time, like `ros2 bag record`). Frames are recorded only with record_images: true.

The bag is closed (metadata.yaml and the MCAP summary written) when the node is destroyed: on
SIGINT, on SIGTERM and at the end of a run. Each trial is flushed to disk as soon as all of it is
written, and only then confirmed on trial_recorder/status (ilc_node waits for that before the
next trial). After SIGKILL the bag has no metadata.yaml and its MCAP file no summary section; a
recorder started again on the same bag_path takes the messages of its complete chunks over into
a new bag at the same path and records on, and says which trials the bag holds whole (ilc_node
plays again the one under way). A finished bag is never overwritten.
"""
from __future__ import annotations

import os
import re
import shutil
import time
import uuid
from collections import Counter
from contextlib import nullcontext
from io import BytesIO

import yaml

from rclpy.clock import Clock as SteadyClock, ClockType
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.rosbag2.storage_mcap import Channel as McapChannel, write_channel, write_string

from . import bag_types, bag_yaml, diagnostics, wire
from .bag_yaml import libyaml_in_rosbags
from .node_common import ExperimentNode, count_refused, run_node
from .process_exit import exit_process
from .recording import TrialLedger, read_unfinished, unfinished_bag
from .wire import format_keys, ros_type_name

# topic, message class, rosbags type name, QoS of the subscription
# topic, message class, QoS of the subscription: every recorded topic of the graph (wire.TOPICS); the
# plot streams only while they are published (publish_plot_streams)
TOPICS = tuple((t.name, t.type, t.sub_qos) for t in wire.TOPICS.values() if t.recorded and not t.name.startswith("plot/"))
IMAGES = ("camera/image_raw", wire.TOPICS["camera/image_raw"].type, wire.TOPICS["camera/image_raw"].sub_qos)
PLOTS = tuple((t, wire.TOPICS[t].type, wire.TOPICS[t].sub_qos) for t in wire.TOPICS if t.startswith("plot/"))
_QOS = {t: q for t, _c, q in TOPICS + (IMAGES,) + PLOTS}
# what the ledger decodes to tell when a trial is wholly in the bag (recording.py)
LEDGER_TOPICS = ("camera/measurement", "stage/ground_truth", "stage/applied_voltage", "estimator/estimate",
                 "estimator/beta", "ilc/metrics")
ANNOUNCE_AFTER = LEDGER_TOPICS  # every publisher of what a trial needs in the bag, matched
KILLED = ".killed"  # an unfinished bag moved aside while its messages are taken over
# without a feedforward that says the graph is matched (a run started by a client other than mems-ilc),
# the announcement waits this long after the publishers appear, for the writers to match the readers
ANNOUNCE_WAIT_S = 0.5
ANNOUNCE_LATEST_S = 5.0  # and announces after this long in any case (a trial short of messages is played again)
INCOMPLETE_AFTER_S = 1.0  # a trial still short of messages this long after its metrics is reported incomplete


def qos_of(topic):
    return _QOS[topic]


def bag_typestore():
    """The rosbags typestore of every type a recorder may record (bag_types: parsed from their definitions)."""
    return bag_types.store_of(tuple(sorted({ros_type_name(cls) for _t, cls, _q in TOPICS + (IMAGES,) + PLOTS})))


ROS_DISTRO = "jazzy"  # the distribution of the rclpy wheels (ros-jazzy-rclpy), as rosbag2 writes ROS_DISTRO


def _qos_time(duration) -> QosTime:
    """An rclpy Duration as rosbag2 writes it (infinite: 9223372036 s 854775807 ns, RMW_DURATION_INFINITE)."""
    ns = int(duration.nanoseconds)
    return QosTime(*divmod(ns, 1_000_000_000))


def bag_qos(qos) -> Qos:
    """An rclpy QoS profile as rosbag2 metadata records it."""
    return Qos(QosHistory(int(qos.history)), int(qos.depth), QosReliability(int(qos.reliability)),
               QosDurability(int(qos.durability)), _qos_time(qos.deadline), _qos_time(qos.lifespan),
               QosLiveliness(int(qos.liveliness)), _qos_time(qos.liveliness_lease_duration),
               bool(qos.avoid_ros_namespace_conventions))


def rihs01_text(type_hash) -> str:
    """rclpy's TypeHash (TopicEndpointInfo.topic_type_hash) as rosbag2 writes it: 'RIHS01_<hex>'."""
    return f"RIHS{int(type_hash.version):02d}_{bytes(type_hash.value).hex()}"


class JazzyWriter(Writer):
    """rosbags' Writer with the metadata rosbag2 on Jazzy writes: ros_distro in metadata.yaml and in the
    MCAP file's rosbag2 metadata record, and topic_type_hash beside offered_qos_profiles in each MCAP
    channel's metadata (rosbags 0.11.9 writes the hash only into metadata.yaml). Its YAML is libyaml's
    (bag_yaml): the same text."""

    fast_yaml = True

    def _yaml(self):
        return libyaml_in_rosbags() if self.fast_yaml else nullcontext()

    def add_connection(self, *args, **kwargs):
        with self._yaml():
            return super().add_connection(*args, **kwargs)

    def open(self):
        super().open()
        storage = self.storage
        if self.storage_plugin is StoragePlugin.MCAP:
            def add_connection(connection, offered_qos_profiles: str):
                meta = BytesIO()
                write_string(meta, "offered_qos_profiles")
                write_string(meta, offered_qos_profiles)
                write_string(meta, "topic_type_hash")
                write_string(meta, connection.digest)
                storage.channels.append(McapChannel(connection.id, connection.msgtype, connection.topic,
                                                    connection.ext.serialization_format, meta.getvalue()))
                storage.channel_stats[connection.id] = 0
                write_channel(storage.chunk.bio, storage.channels[-1], storage.schemas)
            storage.add_connection = add_connection
        close = storage.close

        def close_with_distro(version, metadata: str):
            close(version, self._with_distro(metadata))
        storage.close = close_with_distro

    def close(self):
        with self._yaml():
            super().close()
        self.metapath.write_text(self._with_distro(self.metapath.read_text()))

    def _with_distro(self, text: str) -> str:
        # libyaml's text with its one line replaced is the round trip's (tested); ruamel's (fast_yaml
        # off) wraps long scalars at 80 columns, which the round trip writes as libyaml does
        return _with_distro(text) if self.fast_yaml else _with_distro_yaml(text)


_DISTRO_LINE = re.compile(r"^( *)ros_distro: rosbags$", re.M)  # what rosbags' writer puts there


def _with_distro(text: str) -> str:
    """metadata.yaml's text (whole, or its rosbag2_bagfile_information block) with ros_distro set.

    rosbags writes the line ``ros_distro: rosbags`` (a plain scalar: no quotes, nothing after it):
    that line alone is replaced, the text the YAML round trip below gives for it (tested), in 0.2 ms
    for 6 ms (a bag's close writes its metadata twice, in the time a stopping recorder has). Any
    other text takes the round trip (libyaml)."""
    if len(_DISTRO_LINE.findall(text)) == 1:
        text = _DISTRO_LINE.sub(lambda m: f"{m.group(1)}ros_distro: {ROS_DISTRO}", text)
        return text if text.endswith("\n") else text + "\n"  # as the dump ends (the MCAP's copy is stripped)
    return _with_distro_yaml(text)


def _with_distro_yaml(text: str) -> str:
    """_with_distro by a YAML round trip."""
    doc = yaml.load(text, Loader=bag_yaml.LOADER)
    (doc.get("rosbag2_bagfile_information") or doc)["ros_distro"] = ROS_DISTRO
    return yaml.dump(doc, Dumper=bag_yaml.DUMPER, sort_keys=False)


class TrialRecorder(ExperimentNode):
    schema_name = "trial_recorder"

    def __init__(self, **kwargs):
        super().__init__("trial_recorder", **kwargs)
        path = self.p["bag_path"] or time.strftime(f"mems_ilc_{self.p['experiment'] or 'run'}_%Y%m%d_%H%M%S")
        recovered, killed = [], None
        if os.path.exists(path) or os.path.exists(path + KILLED):
            recovered, killed = self._take_over(path)
        self.path = path
        self.boot = uuid.uuid4().hex[:12]
        self.counts = {}
        self.ledger = TrialLedger(self.key)
        self._seen_metrics = set()
        self._dirty = False
        self._announced = False
        self._connections_made = False  # _make_connections has run
        self._run_matched = False   # a tagged feedforward said the run's graph was matched
        self._ledger_readers = []   # this recorder's readers of ANNOUNCE_AFTER
        self.refused = Counter()    # messages not written, by why and topic (malformed_<topic>), as other nodes count
        self._short_since = {}  # trial key -> when its metrics were found with messages missing
        self._writer = JazzyWriter(path, version=9, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        try:
            self._typestore = bag_typestore()
            topics = TOPICS + ((IMAGES,) if self.p["record_images"] else ()) + \
                (PLOTS if self.p["publish_plot_streams"] else ())
            self._conns, self._bag_conns = {}, {}
            for topic, cls, qos in topics:
                name = self.resolve_topic_name(topic)
                # the bag's connection: made by _make_connections for each topic that has publishers once
                # the trials' readers are matched; else at the topic's first message
                self._conns[name] = (None, topic, cls)
                self.counts[name] = 0
            if killed:
                self._write_recovered(recovered, killed)
            for name, (conn, topic, cls) in self._conns.items():
                sub = self.create_subscription(cls, topic, self._writer_for(conn, name, topic, cls), qos_of(topic),
                                               raw=True, event_callbacks=wire.match_events(self, "sub"))
                if topic in ANNOUNCE_AFTER:
                    self._ledger_readers.append(sub)
            self.pub_status = diagnostics.watch(self, wire.publisher(self, "trial_recorder/status"))
            # announce (with what the bag holds) once the publishers of the trial data are matched, so
            # that a trial played after the announcement is recorded from its first message
            self._started = time.monotonic()
            self.create_timer(0.05, self._tick, clock=SteadyClock(clock_type=ClockType.STEADY_TIME))
        except BaseException:  # interrupted while starting: still leave a closed, readable bag
            self.close()
            raise
        self.get_logger().info(f"recording {len(topics)} topics into {path}")

    # ---- a bag left unfinished by a killed recorder
    def _take_over(self, path):
        """(messages, where the unfinished bag at path was moved); a finished bag is never touched."""
        killed = path + KILLED
        if os.path.exists(killed):
            # an earlier take-over was itself cut short: the original messages are all in `killed`
            # and `path` holds at most a partial copy of them
            if os.path.exists(path):
                shutil.rmtree(path)
        elif unfinished_bag(path):
            os.rename(path, killed)
        else:
            raise ValueError(f"bag path {path!r} exists: the recorder never overwrites a bag")
        messages, note = read_unfinished(killed)
        self.get_logger().warn(f"{path} was left unfinished (recorder killed): {len(messages)} messages "
                               f"recovered ({note}); recording goes on in the same bag")
        return messages, killed

    def _write_recovered(self, messages, killed):
        skipped = 0
        for topic, t_ns, raw in messages:
            entry = self._conns.get(topic)
            if entry is None:
                skipped += 1
                continue
            conn, rel, cls = entry
            self._file(conn, topic, rel, cls, raw, t_ns)
        self.ledger.ready()
        self._flush()
        shutil.rmtree(killed)  # every message is in the new bag, on disk
        if skipped:
            self.get_logger().warn(f"{skipped} recovered messages of topics this recorder does not record: dropped")

    # ---- writing
    def _file(self, conn, name, rel, cls, raw, t_ns):
        """Write one message; returns False for bytes that are no message of the topic's type (every reader
        of the bag would fail on them) and for a copy of a trial's metrics already in the bag."""
        try:
            if cls is wire.DiagnosticStatus:  # its values read below, and by the ledger: one decode
                msg = wire.decode_checked(cls, raw)
            elif cls in wire.RAW_TYPES:  # cdr.py's reading, strict as the bag's readers are
                wire.check_decodes(cls, raw)
                msg = raw  # the ledger parses the bytes: wire keeps the parse for all their readers
            else:  # the bag's readers' own reading (rosbags): its message has the fields the ledger reads
                msg = self._typestore.deserialize_cdr(bytes(raw), ros_type_name(cls))
            v = wire.status_values(msg) if rel == "ilc/metrics" else None
        except Exception:  # noqa: BLE001 - bytes from any peer: whatever fails to decode is not written
            count_refused(self, f"malformed_{rel}", self.get_logger().warn,
                          f"{name}: a message that does not decode as {ros_type_name(cls)}: "
                          "not written (counted in trial_recorder/status refused_malformed_*)")
            return False
        if v is not None:
            key = (v.get("run"), v.get("trial"), v.get("attempts"), v.get("record_frames"))
            if key in self._seen_metrics:  # a latched copy re-delivered to a restarted recorder
                return False
            self._seen_metrics.add(key)
        self._writer.write(self._connection(name, rel, cls), t_ns, raw)
        self.counts[name] += 1
        self._dirty = True
        if rel in LEDGER_TOPICS:
            self.ledger.add(rel, msg)
        return True

    def _connection(self, name, rel, cls):
        """The bag's connection of topic name, made like rosbag2 does when it records a topic it has
        discovered: the QoS its publishers offer and its type hash, from the graph
        (get_publishers_info_by_topic); a topic with no publisher in the graph (messages taken over from
        a killed recorder's bag) gets what the topic table says its publisher offers."""
        conn = self._bag_conns.get(name)
        if conn is None:
            msgtype = ros_type_name(cls)
            infos = self.get_publishers_info_by_topic(name)
            qos = [bag_qos(i.qos_profile) for i in infos] or [bag_qos(wire.TOPICS[rel].qos)]
            digest = rihs01_text(infos[0].topic_type_hash) if infos else self._typestore.hash_rihs01(msgtype)
            msgdef, _ = self._typestore.generate_msgdef(msgtype, ros_version=2)
            conn = self._bag_conns[name] = self._writer.add_connection(
                name, msgtype, msgdef=msgdef, rihs01=digest, offered_qos_profiles=qos)
        return conn

    def _make_connections(self):
        """The bag's connection of every topic that has publishers now, as rosbag2's recorder creates a topic
        when it subscribes to it: made before the trials (about 0.5 ms each: the graph's publishers, the
        type's definition, the MCAP schema and channel), not at their first messages in trial 1."""
        self._connections_made = True
        for name, (_conn, rel, cls) in self._conns.items():
            if name not in self._bag_conns and self.count_publishers(name) > 0:
                self._connection(name, rel, cls)

    def _writer_for(self, conn, name, rel, cls):
        def write(data: bytes):
            if self._writer is None:
                return
            if not self._announced and rel == "ilc/feedforward" and self._says_matched(data):
                self._run_matched = True
                if self._readers_matched():
                    self._announce()
            if self._file(conn, name, rel, cls, data, self.get_clock().now().nanoseconds) and rel in LEDGER_TOPICS:
                self._confirm()
        return write

    def _confirm(self):
        """Trials whose every message is now written: on disk first, then confirmed to ilc_node."""
        done = self.ledger.ready()
        if done:
            self._flush()
            if self._announced:
                self._publish_status("recorded", done)

    def _flush(self):
        """The bag's pending chunk to the file and the file to the OS: a SIGKILL from now on loses none of it."""
        storage = self._writer.storage if self._writer is not None else None
        if storage is None or not self._dirty:
            return
        if storage.chunk.bio.tell():
            storage.close_chunk()
        storage.bio.flush()
        os.fsync(storage.bio.fileno())
        self._dirty = False

    def _tick(self):
        if self._writer is None:
            return
        now = time.monotonic()
        if not self._announced:
            waited = now - self._started
            if not self._connections_made and self._readers_matched():
                self._make_connections()
            if self._run_matched and self._readers_matched():
                self._announce()
            elif (all(self.count_publishers(t) > 0 for t in ANNOUNCE_AFTER) and waited > ANNOUNCE_WAIT_S) \
                    or waited > ANNOUNCE_LATEST_S:
                self._announce()
            return
        # a trial whose messages did not all reach the recorder (say, sent before it was matched)
        # never becomes complete: say so, and ilc_node plays it again
        short = self.ledger.waiting()
        for key in list(self._short_since):
            if key not in short:
                del self._short_since[key]
        late = []
        for key, missing in short.items():
            since = self._short_since.setdefault(key, now)
            if since is not None and now - since > INCOMPLETE_AFTER_S:
                late.append(key)
                self._short_since[key] = None  # reported once
                self.get_logger().warn(f"trial {key[1]} attempt {key[2]} (run {key[0]}) lacks messages in the "
                                       f"bag: {missing}")
        if late:
            self._publish_status("incomplete", [], incomplete=late)

    def _announce(self):
        if not self._connections_made:  # announced at the run's word before a tick saw the readers matched
            self._make_connections()
        self._announced = True
        self._publish_status("recording", [])

    def _says_matched(self, data: bytes) -> bool:
        """A feedforward that says, tagged, that the run's driver saw every writer and reader of the graph
        matched before it started the run (meta matched=1, as stage_node reads it). With this recorder's own
        readers matched too (a recorder restarted mid-run gets trial 1's latched copy, whose word was about
        its predecessor), the recording starts at once, with no ANNOUNCE_WAIT_S."""
        try:
            meta, _u = wire.parse_series(data, key=self.key)
        except Exception:  # noqa: BLE001 - bytes from any peer: what does not decode says nothing
            return False
        return meta.get("matched") == "1"

    def _readers_matched(self) -> bool:
        """Each reader of what a trial needs in the bag has matched every writer the graph shows (at least one)."""
        for sub in self._ledger_readers:
            writers = self.count_publishers(sub.topic_name)
            if writers == 0 or sub.get_publisher_count() < writers:
                return False
        return True

    def _publish_status(self, message, keys, incomplete=()):
        self.pub_status.publish(wire.status_msg("trial_recorder", wire.WARN if incomplete else wire.OK, message, {
            "path": self.path, "boot": self.boot, "ilc_metrics": len(self.ledger.complete),
            "messages": sum(self.counts.values()), "recorded": format_keys(keys),
            "complete": format_keys(self.ledger.complete) if message == "recording" else "",
            "incomplete": format_keys(incomplete),
            **{f"refused_{k}": n for k, n in sorted(self.refused.items())}}, key=self.key, raw=True))

    def close(self):
        """Write metadata.yaml and the MCAP summary; safe to call twice."""
        if self._writer is not None:
            writer, self._writer = self._writer, None
            writer.close()

    def destroy_node(self):
        self.close()
        return super().destroy_node()


def main(args=None):
    """The node's process (its console script): run_node, then exit_process with its code."""
    exit_process(run_node(TrialRecorder, args))


if __name__ == "__main__":
    main()
