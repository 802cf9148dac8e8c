"""Parses an OpenMetrics exposition on standard input with the Python
Prometheus client's strict parser and prints its samples as JSON lines:
{"name": ..., "labels": {...}, "value": ...}. A text the parser refuses
exits non-zero with its reason.
"""

import json
import sys

from prometheus_client.openmetrics.parser import text_string_to_metric_families

for family in text_string_to_metric_families(sys.stdin.read()):
    for s in family.samples:
        print(json.dumps({"name": s.name, "labels": s.labels, "value": s.value}))
