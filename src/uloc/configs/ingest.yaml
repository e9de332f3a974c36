# python -m uloc ingest bag=<file.bag or folder> poses=<pose_inW.csv> out=<packed.csv> [options]
defaults:
  - _self_

task_name: ingest
bag: ???            # a .bag file or a folder of them (the UWB bags of one sequence)
poses: ???          # body poses: [num] t x y z qx qy qz qw (MCD's pose_inW.csv)
out: ???            # the packed CSV to write
tag_topics: null    # {topic: tag index}; null: the digit after "tag" in the topic (/ltp_tag0/nlnf3 -> 0)
anchor_ids: null    # {node id: anchor column 0..9}; null: the node id itself
anchor_roles: [1]   # node roles that are anchors (LinktrackNode2.role; 1 = anchor)
n_anchors: 10
bin_s: 0.05         # row width, seconds
levers:             # tag lever arms in the body frame, metres (the vehicle calibration; 0.80 m apart)
  0: [0.4, 0.0, 0.0]
  1: [-0.4, 0.0, 0.0]

hydra:
  run:
    dir: outputs/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
  help:
    app_name: uloc ingest
    template: |-
      python -m uloc ingest bag=<file.bag|folder> poses=<pose file> out=<packed.csv> [options]

      Reads the nlink_parser/LinktrackNodeframe3 topics (*/nlnf3) of MCD UWB bags with the message
      definitions embedded in the bags (with or without a Header; without, the bag record time),
      bins them into 50 ms rows, adds both tag positions from the body poses (position linear,
      orientation slerp, plus the lever arms) and writes the packed MCD layout (67 columns).

      Options:
        bag=PATH            a .bag file or a folder of .bag files (required)
        poses=PATH          body poses, columns [num] t x y z qx qy qz qw (required)
        out=PATH            the packed CSV to write (required)
        tag_topics={T: K}   topic -> tag index (default: digit after "tag" in the topic name)
        anchor_ids={ID: A}  node id -> anchor column 0..9 (default: the node id)
        anchor_roles=[1]    node roles that count as anchors
        bin_s=0.05          row width in seconds
        levers.0=[x,y,z]    tag 0 lever arm in the body frame, metres (default [0.4, 0, 0])
        levers.1=[x,y,z]    tag 1 lever arm (default [-0.4, 0, 0])

      Rows: one per 50 ms bin with a time from the message stamps; rows without ranges and rows
      outside the pose time span are dropped; empty cells 0.0 / -200.0 / -200.0; per tag and anchor
      and bin the range nearest the bin centre is kept. A summary is printed at the end.
