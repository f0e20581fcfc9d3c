# Example: the default hierarchy without the speed-limit rule (e.g. for data whose map has no
# reliable speed limits).
base: 2.01
step_sharpness: 30.0
rules:
  - {name: collision, margin: 0.0, scale: 1.0, candidates: 4, saturation: 2.0, ignore_followers: true, interval: [0, 3]}
  - {name: lane_keeping, threshold: 1.0, scale: 1.0}
  - {name: lane_heading, threshold: 0.3, scale: 4.0}
