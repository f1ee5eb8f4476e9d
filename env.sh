# Source me: `source env.sh` at the repo root gives a shell with the evspec venv (which
# doubles as the ROS 2 Jazzy underlay), the built workspace overlay (install/) and the safe
# DDS defaults of these machines. `make setup` creates everything this file points at.
#   source env.sh                 venv + overlay + DDS defaults
#   source env.sh --underlay-only venv + DDS defaults (what the build itself uses)
# With a stock ROS 2 Jazzy install and no .venv, /opt/ros/jazzy is the underlay instead.

_evspec_root=$(cd "$(dirname "${BASH_SOURCE[0]:-$0}")" && pwd)
_evspec_venv="$_evspec_root/.venv"

if [[ -x $_evspec_venv/bin/python ]]; then
  export VIRTUAL_ENV="$_evspec_venv"
  case ":$PATH:" in *":$_evspec_venv/bin:"*) ;; *) export PATH="$_evspec_venv/bin:$PATH" ;; esac
  # The venv is the ROS underlay: its share/ holds the ament index and CMake configs.
  for _var in AMENT_PREFIX_PATH CMAKE_PREFIX_PATH; do
    case ":${!_var:-}:" in *":$_evspec_venv:"*) ;; *) export "$_var=$_evspec_venv${!_var:+:${!_var}}" ;; esac
  done
elif [[ -f /opt/ros/jazzy/setup.bash ]]; then
  # shellcheck source=/dev/null
  source /opt/ros/jazzy/setup.bash
else
  echo "env.sh: no .venv and no /opt/ros/jazzy; run 'make setup' first" >&2
fi

if [[ ${1:-} != --underlay-only && -f $_evspec_root/install/setup.bash ]]; then
  # shellcheck source=/dev/null
  source "$_evspec_root/install/setup.bash"
  # The overlay's setup.bash rebuilds AMENT_PREFIX_PATH from prefixes that have a
  # local_setup file; the venv has none, so put it back behind the overlay.
  if [[ -x $_evspec_venv/bin/python ]]; then
    case ":$AMENT_PREFIX_PATH:" in *":$_evspec_venv:"*) ;; *) export AMENT_PREFIX_PATH="$AMENT_PREFIX_PATH:$_evspec_venv" ;; esac
  fi
fi

# ros2cli has no PyPI wheels: without a real `ros2`, scripts/bin/ros2 gives `ros2 run` and
# `ros2 pkg executables` (the documented way to start every node and tool).
if ! command -v ros2 >/dev/null 2>&1; then
  case ":$PATH:" in *":$_evspec_root/scripts/bin:"*) ;; *) export PATH="$_evspec_root/scripts/bin:$PATH" ;; esac
fi

# DDS stays on this machine: without this Fast DDS multicasts discovery onto the LAN.
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export ROS_DOMAIN_ID=${ROS_DOMAIN_ID:-42}
export RMW_IMPLEMENTATION=${RMW_IMPLEMENTATION:-rmw_fastrtps_cpp}
# Large shared-memory segments for the ~45 MB/s scan stream, UDP on loopback only
# (why: evspec_driver/config/fastdds_evspec.xml).
export FASTRTPS_DEFAULT_PROFILES_FILE=${FASTRTPS_DEFAULT_PROFILES_FILE:-$_evspec_root/evspec_driver/config/fastdds_evspec.xml}
export EVSPEC_ROOT="$_evspec_root"
unset _evspec_root _evspec_venv _var
