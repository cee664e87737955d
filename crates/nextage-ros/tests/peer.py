#!/usr/bin/python3
"""A stand-in for the Nextage Open stack, written with the reference client
(rospy): it publishes /joint_states and a head-camera image, serves the
gripper services, and records every command it receives. The Rust tests in
tests/ros_master.rs start it to check the bridge against real ROS peers.

Run with Debian's /usr/bin/python3 (rospy is packaged for it). It prints
`ready` once its topics and services are up, and on SIGTERM (or after
--duration) writes what it received as JSON to --out and exits.
"""

import argparse
import json
import random
import signal
import sys
import threading

import rospy
from sensor_msgs.msg import Image, JointState
from std_srvs.srv import Empty, EmptyResponse
from trajectory_msgs.msg import JointTrajectory

p = argparse.ArgumentParser()
p.add_argument("--out", required=True)
p.add_argument("--rate", type=float, default=50.0)
p.add_argument("--duration", type=float, default=60.0)
p.add_argument("--image-topic", default="/CAMERA_HEAD_L/image_raw")
p.add_argument("--encoding", default="rgb8")
p.add_argument("--size", default="112x112")
p.add_argument("--omit", default="", help="a joint left out of /joint_states")
p.add_argument("--no-images", action="store_true")
p.add_argument("--stop-states-after", type=float, default=-1.0,
               help="stop publishing joint states after this many seconds")
args = p.parse_args()

ARMS = ["RARM_JOINT%d" % k for k in range(6)] + ["LARM_JOINT%d" % k for k in range(6)]
OTHERS = ["CHEST_JOINT0", "HEAD_JOINT0", "HEAD_JOINT1"]
lock = threading.Lock()
# The robot's pose: RARM_JOINTk = 0.1 k, LARM_JOINTk = -0.1 k until commanded.
position = {n: (0.1 if n.startswith("R") else -0.1) * int(n[-1]) for n in ARMS}
position.update({"CHEST_JOINT0": 0.0, "HEAD_JOINT0": 0.0, "HEAD_JOINT1": 1.22})
received = {"commands": [], "grippers": [], "states_published": 0, "images_published": 0}
# One line at a time: print() writes the text and its newline in two
# calls, so two subscriber threads reporting at once could run their lines
# together, and the test would miss both reports.
out_lock = threading.Lock()


def say(line):
    with out_lock:
        sys.stdout.write(line + "\n")
        sys.stdout.flush()


rospy.init_node("nextage_peer", disable_signals=True)


def on_command(topic):
    def cb(msg):
        with lock:
            pts = [{"positions": list(pt.positions),
                    "time_from_start": pt.time_from_start.to_sec()} for pt in msg.points]
            received["commands"].append({"topic": topic, "joint_names": list(msg.joint_names),
                                         "points": pts})
            if msg.points:
                for n, q in zip(msg.joint_names, msg.points[-1].positions):
                    position[n] = q
            count = len(received["commands"])
        # Tells the test how many commands have arrived, the last one's
        # topic and first joint value, so that it can wait for a given
        # command (outside the lock: a test that does not read these lines
        # never holds up the peer's record).
        q0 = repr(msg.points[-1].positions[0]) if msg.points and msg.points[-1].positions else "none"
        say("commands %d %s %s" % (count, topic, q0))
    return cb


command_subscribers = []
for g in ("rarm", "larm"):
    t = "/%s_controller/command" % g
    command_subscribers.append(
        rospy.Subscriber(t, JointTrajectory, on_command(t), queue_size=100))


def gripper(name):
    def cb(_req):
        with lock:
            received["grippers"].append(name)
        return EmptyResponse()
    return cb


services = [rospy.Service("/nextage_hand_dio/gripper_%s_%s" % (w, s), Empty,
                          gripper("%s_%s" % (w, s)))
            for w in ("open", "close") for s in ("r", "l")]

states = rospy.Publisher("/joint_states", JointState, queue_size=10)
images = rospy.Publisher(args.image_topic, Image, queue_size=2)
w, h = (int(v) for v in args.size.split("x"))
frame = Image(height=h, width=w, encoding=args.encoding, is_bigendian=0, step=w * 3,
              data=bytes((x * 7 + y * 3) % 256 for y in range(h) for x in range(w) for _ in range(3)))
names = [n for n in ARMS + OTHERS if n != args.omit]
rng = random.Random(1)
done = threading.Event()


def finish(*_):
    with lock:
        with open(args.out + ".tmp", "w") as f:
            json.dump(received, f)
    import os
    os.replace(args.out + ".tmp", args.out)
    done.set()


signal.signal(signal.SIGTERM, finish)
signal.signal(signal.SIGINT, finish)
say("ready")
# A message published before a subscriber's connection is up is lost:
# "connected" tells the test when both command subscriptions are.
connected = False
start = rospy.get_time()
rate = rospy.Rate(args.rate)
while not done.is_set() and rospy.get_time() - start < args.duration:
    now = rospy.get_time() - start
    if not connected and all(c.get_num_connections() > 0 for c in command_subscribers):
        connected = True
        say("connected")
    order = names[:]
    rng.shuffle(order)  # the bridge must match by name, not by order
    if args.stop_states_after < 0 or now < args.stop_states_after:
        with lock:
            msg = JointState(name=order, position=[position[n] for n in order])
        msg.header.stamp = rospy.Time.now()
        states.publish(msg)
        received["states_published"] += 1
    if not args.no_images:
        frame.header.stamp = rospy.Time.now()
        images.publish(frame)
        received["images_published"] += 1
    try:
        rate.sleep()
    except rospy.ROSInterruptException:
        break
if not done.is_set():
    finish()
sys.exit(0)
