"""The finger rig as SSP 1.0 packages: ``FingerRig.ssp`` (finger + palm/arm + shaker + excitation)
and ``FingerOnHandle.ssp`` (finger + palm/arm on a prescribed handle motion).

Why: a co-simulation engine other than ours (libcosim, through libcosimpy's ``from_ssp_file``)
loads and runs the whole rig from one file, with no Python model code. A package is a zip:

- ``SystemStructure.ssd``: the components (``resources/*.fmu``), their connectors, the
  connections, the static grip as a parameter binding (``parameters.ssv``), and the
  communication step in the OSP annotation libcosim reads (``osp:FixedStepAlgorithm``);
- ``resources/FingerFE_native.fmu``, ``resources/PalmArm.fmu`` (``lumped.palm_arm``) and either
  ``resources/Shaker.fmu`` (``lumped.shaker.triaxial_shaker_block``) with
  ``resources/ShakerDrive.fmu`` (the coil voltages' sine, as step averages for that step), or
  ``resources/HandleSine.fmu`` (``fingervib.cosim.SineHandle``'s step averages).

Connections (``rig_connections``): the drive's voltages feed the shaker; the shaker's handle
acceleration feeds the finger's ``handle_acc_*``, its displacement and velocity the palm's
``handle_disp_*``/``handle_vel_*``; the palm's link force on the handle is the shaker's
``handle_ext_force_*``; the finger's ``mcp_force_*`` drives the palm, whose ``palm_acc_*`` is the
finger's ``mcp_acc_*`` (the palm loop). The finger's contact force on the handle is not fed back
(the FMU has no such output: the FE model prescribes the handle motion). The finger and the
shaker's displacement and velocity are strictly proper (ModelStructure), so no loop has an
algebraic part and a plain fixed-step (Jacobi) master such as libcosim's runs it without loop
handling; ``fingervib.cosim.simulate_jacobi`` is that algorithm over fmpy (README, "The rig as
an SSP").
"""
from __future__ import annotations

import zipfile
from pathlib import Path
from xml.etree.ElementTree import Element, SubElement, tostring

from fmpy import read_model_description

from .native_fmu import ZIP_FILE_MODE, zip_put

SSD = "http://ssp-standard.org/SSP1/SystemStructureDescription"
SSC = "http://ssp-standard.org/SSP1/SystemStructureCommon"
SSV = "http://ssp-standard.org/SSP1/SystemStructureParameterValues"
OSP = "http://opensimulationplatform.com/SSP/OSPAnnotations"
AXES = "xyz"


def handle_connections() -> list[tuple[str, str, str, str]]:
    """(start element, start connector, end element, end connector) of ``FingerOnHandle.ssp``:
    the handle motion prescribed by the element ``handle``."""
    c = []
    for a in AXES:
        c.append(("handle", f"handle_acc_{a}", "finger", f"handle_acc_{a}"))
        c.append(("handle", f"handle_disp_{a}", "palm", f"handle_disp_{a}"))
        c.append(("handle", f"handle_vel_{a}", "palm", f"handle_vel_{a}"))
        c.append(("finger", f"mcp_force_{a}", "palm", f"mcp_force_{a}"))
        c.append(("palm", f"palm_acc_{a}", "finger", f"mcp_acc_{a}"))
    return c


def rig_connections() -> list[tuple[str, str, str, str]]:
    """The connections of ``FingerRig.ssp``: elements ``drive``, ``shaker``, ``palm``, ``finger``."""
    c = []
    for a in AXES:
        c.append(("drive", f"shaker_voltage_{a}", "shaker", f"shaker_voltage_{a}"))
        c.append(("shaker", f"handle_acc_{a}", "finger", f"handle_acc_{a}"))
        c.append(("shaker", f"handle_disp_{a}", "palm", f"handle_disp_{a}"))
        c.append(("shaker", f"handle_vel_{a}", "palm", f"handle_vel_{a}"))
        c.append(("palm", f"palm_force_on_handle_{a}", "shaker", f"handle_ext_force_{a}"))
        c.append(("finger", f"mcp_force_{a}", "palm", f"mcp_force_{a}"))
        c.append(("palm", f"palm_acc_{a}", "finger", f"mcp_acc_{a}"))
    return c


def system_structure(components: dict[str, Path], connections, dt: float, stop_time: float,
                     name: str = "FingerRig", description: str = "") -> bytes:
    """``SystemStructure.ssd`` for ``components`` (element name -> FMU path; the FMUs go to
    ``resources/<file name>``) and ``connections`` (``rig_connections``' format); the element
    ``finger`` takes its static grip from ``resources/parameters.ssv``."""
    root = Element("ssd:SystemStructureDescription", {
        "xmlns:ssd": SSD, "xmlns:ssc": SSC, "xmlns:ssv": SSV, "xmlns:osp": OSP,
        "version": "1.0", "name": name})
    system = SubElement(root, "ssd:System", name=name, description=description)
    elements = SubElement(system, "ssd:Elements")
    for name, path in components.items():
        md = read_model_description(str(path))
        comp = SubElement(elements, "ssd:Component", name=name, source=f"resources/{Path(path).name}",
                          type="application/x-fmu-sharedlibrary")
        conns = SubElement(comp, "ssd:Connectors")
        for v in md.modelVariables:
            if v.causality in ("input", "output", "parameter"):
                cn = SubElement(conns, "ssd:Connector", name=v.name, kind=v.causality)
                SubElement(cn, "ssc:Real", **({"unit": v.unit} if v.unit else {}))
        if name == "finger":  # the static grip: a parameter set in its own .ssv file
            pb = SubElement(SubElement(comp, "ssd:ParameterBindings"), "ssd:ParameterBinding",
                            source="resources/parameters.ssv")
            pb.set("type", "application/x-ssp-parameter-set")
    conns_el = SubElement(system, "ssd:Connections")
    for se, sc, ee, ec in connections:
        SubElement(conns_el, "ssd:Connection", startElement=se, startConnector=sc, endElement=ee,
                   endConnector=ec)
    de = SubElement(root, "ssd:DefaultExperiment", startTime="0.0", stopTime=repr(float(stop_time)))
    ann = SubElement(SubElement(de, "ssd:Annotations"), "ssc:Annotation", type="com.opensimulationplatform")
    SubElement(SubElement(ann, "osp:Algorithm"), "osp:FixedStepAlgorithm", baseStepSize=repr(float(dt)))
    return b'<?xml version="1.0" encoding="UTF-8"?>\n' + tostring(root, encoding="utf-8")


def parameter_values(grip_N: float) -> bytes:
    root = Element("ssv:ParameterSet", {"xmlns:ssv": SSV, "xmlns:ssc": SSC, "version": "1.0",
                                        "name": "static_grip"})
    p = SubElement(SubElement(root, "ssv:Parameters"), "ssv:Parameter", name="grip_force_N_static")
    SubElement(p, "ssv:Real", value=repr(float(grip_N)), unit="N")
    return b'<?xml version="1.0" encoding="UTF-8"?>\n' + tostring(root, encoding="utf-8")


def write_ssp(out, name: str, components: dict, connections, grip_N: float, dt: float,
              stop_time: float, description: str) -> Path:
    """Write ``out/<name>.ssp`` (module docstring) and return its path."""
    comps = {k: Path(v) for k, v in components.items()}
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ssp = out / f"{name}.ssp"
    part = ssp.with_name(ssp.name + ".part")
    with zipfile.ZipFile(part, "w", zipfile.ZIP_DEFLATED) as z:
        zip_put(z, "SystemStructure.ssd",
                system_structure(comps, connections, dt, stop_time, name, description), ZIP_FILE_MODE)
        zip_put(z, "resources/parameters.ssv", parameter_values(grip_N), ZIP_FILE_MODE)
        for p in comps.values():
            zip_put(z, f"resources/{p.name}", p.read_bytes(), ZIP_FILE_MODE)
    part.replace(ssp)
    return ssp


def write_rig_ssp(out, finger_fmu, palm_fmu, shaker_fmu, drive_fmu, grip_N: float, dt: float,
                  stop_time: float = 0.1) -> Path:
    """``out/FingerRig.ssp``: finger + palm/arm + shaker + excitation (``rig_connections``)."""
    return write_ssp(out, "FingerRig", {"finger": finger_fmu, "palm": palm_fmu, "shaker": shaker_fmu,
                                        "drive": drive_fmu}, rig_connections(), grip_N, dt, stop_time,
                     "FE finger (ROM) on a handle moved by a triaxial shaker (lumped.shaker) under a "
                     "sine coil voltage; MCP joint held by the palm/arm mass (lumped.palm_arm), "
                     "whose handle links load the shaker")


def write_handle_ssp(out, finger_fmu, palm_fmu, handle_fmu, grip_N: float, dt: float,
                     stop_time: float = 0.1) -> Path:
    """``out/FingerOnHandle.ssp``: finger + palm/arm on a prescribed handle motion
    (``handle_connections``)."""
    return write_ssp(out, "FingerOnHandle", {"finger": finger_fmu, "palm": palm_fmu,
                                             "handle": handle_fmu}, handle_connections(), grip_N,
                     dt, stop_time, "FE finger (ROM) on a prescribed handle motion, MCP joint held "
                                    "by the palm/arm mass (lumped.palm_arm)")
