"""A campaign's checks as JUnit XML (``rig campaign --junit FILE``), the format CI servers read.

One ``testsuite`` per campaign; one ``testcase`` per trial and criterion check (a criterion
that applies to both axes or several frequencies of a trial gives one case for each), named
``criterion N: <what> [<where>]`` in class ``<campaign>.<trial id>``, with the measured value and
the limits as properties and in the failure message. A trial that failed to run is one case with
an ``error``; a trial refused as expected, or one no criterion applies to, one passing case. The
suite's properties identify the software and the machine (as the index does).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from datetime import datetime, timezone
from pathlib import Path

from rig.campaigns.campaign import CampaignResult, Criterion
from rig.core.provenance import identification


def _value(v) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "none"
    return f"{v:.6g}"


def _limits(c: Criterion | None) -> str:
    if c is None:
        return ""
    parts = ([f">= {c.min:g}"] if c.min is not None else []) + ([f"<= {c.max:g}"] if c.max is not None else [])
    return " and ".join(parts)


def junit_tree(result: CampaignResult) -> ET.ElementTree:
    camp = result.campaign
    criteria = {c.index: c for c in camp.criteria}
    suites = ET.Element("testsuites", name=f"pts-rig campaign {camp.name}")
    suite = ET.SubElement(suites, "testsuite", name=camp.name,
                          timestamp=datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%S"),
                          hostname=identification()["host"], time=f"{result.wall_s:.3f}")
    props = ET.SubElement(suite, "properties")
    for k, v in {**identification(), "campaign_source": camp.source, "workers": str(result.workers)}.items():
        ET.SubElement(props, "property", name=k, value=str(v))
    tests = failures = errors = 0
    for o in result.outcomes:
        cls = f"{camp.name}.{o.spec.id}"
        per_case = o.wall_s / max(1, len(o.checks))
        if o.status == "error":
            case = ET.SubElement(suite, "testcase", classname=cls, name="trial runs", time=f"{o.wall_s:.3f}")
            ET.SubElement(case, "error", message=o.reason, type="trial").text = o.reason
            tests, errors = tests + 1, errors + 1
            continue
        if not o.checks:
            name = "refused as expected" if o.status == "refused" else "trial completes"
            case = ET.SubElement(suite, "testcase", classname=cls, name=name, time=f"{o.wall_s:.3f}")
            if o.status == "refused":
                ET.SubElement(case, "system-out").text = o.reason
            tests += 1
            continue
        for ch in o.checks:
            crit = criteria.get(ch["criterion"])
            where = f" [{ch['where']}]" if ch["where"] else ""
            case = ET.SubElement(suite, "testcase", classname=cls, name=f"criterion {ch['criterion']}: "
                                 f"{ch['what']}{where}", time=f"{per_case:.3f}")
            cprops = ET.SubElement(case, "properties")
            ET.SubElement(cprops, "property", name="value", value=_value(ch["value"]))
            if crit is not None:
                ET.SubElement(cprops, "property", name="metric", value=crit.metric)
                if crit.min is not None:
                    ET.SubElement(cprops, "property", name="min", value=f"{crit.min:g}")
                if crit.max is not None:
                    ET.SubElement(cprops, "property", name="max", value=f"{crit.max:g}")
            text = f"measured {_value(ch['value'])}, limit {_limits(crit)}"
            if not ch["ok"]:
                ET.SubElement(case, "failure", message=text, type="criterion").text = (
                    f"{o.spec.id}: {ch['what']}{where}: {text}")
                failures += 1
            else:
                ET.SubElement(case, "system-out").text = text
            tests += 1
    for el in (suites, suite):
        el.set("tests", str(tests))
        el.set("failures", str(failures))
        el.set("errors", str(errors))
    suite.set("skipped", "0")
    ET.indent(suites)
    return ET.ElementTree(suites)


def write_junit(result: CampaignResult, path: str | Path) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    junit_tree(result).write(p, encoding="utf-8", xml_declaration=True)
    return p
