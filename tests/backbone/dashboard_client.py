"""An outside dashboard: plain zenoh + msgpack + jsonschema, no flexcell import. Prints one message as JSON."""

import json
import sys
import threading
from pathlib import Path

import jsonschema
import msgpack
import zenoh

endpoint, key, schema_dir = sys.argv[1], sys.argv[2], Path(sys.argv[3])
index = json.loads((schema_dir / "index.json").read_text())
conf = zenoh.Config()
conf.insert_json5("mode", '"client"')
conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
conf.insert_json5("scouting/multicast/enabled", "false")
done = threading.Event()


def on_sample(sample):
    env = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
    entry = index["messages"][env["schema"]]
    schema = json.loads((schema_dir / entry["file"]).read_text())
    jsonschema.validate(env, schema)
    print(json.dumps({"schema": env["schema"], "body": env["body"]}), flush=True)
    done.set()


with zenoh.open(conf) as session:
    session.declare_subscriber(key, on_sample)
    print("subscribed", flush=True)
    done.wait(20)
assert not any(m == "shared" or m.startswith(("shared.", "drivers", "services")) for m in sys.modules)
