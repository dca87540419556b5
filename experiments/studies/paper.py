"""The paper's published numbers (Tables 1-3 of Section 5), for side-by-side comparison only.

Figures 3 and 5 are plots without numbers in the text; what the paper claims about them is quoted
in ``CLAIMS``. Column order of Table 2 and Table 3 rows: HEPN, MLP, ESP, GraphSAGE, GCS.
"""
from __future__ import annotations

TABLE1 = {  # converged return at N = 10: Rendezvous, Pursuit, Collection
    "hepn": (-15.2, -43.1, 2319.2),
    "epn": (-16.3, -51.6, 2168.4),
    "hpn": (-29.7, -56.1, 2137.9),
    "gpn": (-33.0, -58.5, 2103.0),
}

TABLE2_METHODS = ("hepn", "mlp", "esp", "graphsage", "gcs")
TABLE2 = {  # (task, N) -> converged return per method in TABLE2_METHODS order
    ("rendezvous", 5): (-21.8, -29.9, -29.3, -26.1, -35.8),
    ("rendezvous", 15): (-24.1, -33.9, -34.7, -33.1, -34.7),
    ("rendezvous", 20): (-24.6, -38.7, -35.0, -33.9, -40.0),
    ("rendezvous", 30): (-25.4, -34.9, -35.8, -35.3, -39.2),
    ("pursuit", 5): (-67.1, -73.3, -79.6, -73.1, -75.3),
    ("pursuit", 15): (-36.6, -51.6, -48.3, -47.4, -59.1),
    ("pursuit", 20): (-30.3, -51.1, -47.0, -48.5, -69.2),
    ("pursuit", 30): (-25.3, -55.9, -53.4, -47.7, -67.5),
    ("collection", 5): (2295.4, 2183.9, 1989.5, 2105.4, 2283.0),
    ("collection", 15): (2209.9, 1273.9, 1552.8, 1330.7, 1106.7),
    ("collection", 20): (2295.8, 603.3, 1151.3, 795.8, 337.9),
    ("collection", 30): (2297.7, 1054.4, 767.3, 966.5, 146.9),
}

TABLE3 = {  # method -> {task: (three behaviour metrics, see evaluate.BEHAVIOUR_COLUMNS)}
    "hepn": {"rendezvous": (1571.3, 77.7, 1.1), "pursuit": (12.5, 47.8, 27.5),
             "collection": (11.4, 3.0, 1.6)},
    "mlp": {"rendezvous": (2957.5, 2119.0, 722.6), "pursuit": (16.2, 51.8, 32.3),
            "collection": (21.5, 10.2, 5.6)},
    "esp": {"rendezvous": (2835.3, 2276.7, 592.6), "pursuit": (16.7, 51.5, 32.1),
            "collection": (12.3, 10.3, 7.4)},
    "graphsage": {"rendezvous": (2987.0, 1937.1, 414.5), "pursuit": (16.8, 50.6, 30.8),
                  "collection": (25.8, 12.8, 1.8)},
    "gcs": {"rendezvous": (2634.5, 1653.5, 227.2), "pursuit": (15.5, 52.2, 31.2),
            "collection": (23.9, 12.36, 5.6)},
}

CLAIMS = {
    "main": "Fig. 3: HEPN converges faster and to a higher return than MLP, ESP, GraphSAGE and "
            "GCS on all three tasks (5 seeds); on Rendezvous ESP is the best baseline and GCS, "
            "GraphSAGE beat MLP; on Pursuit ESP is below MLP; on Collection ESP is only slightly "
            "above MLP and GraphSAGE/GCS converge slower but higher than MLP/ESP.",
    "ablation": "Table 1: HEPN > EPN > HPN > GPN on every task; removing the hierarchy costs a "
                "little, removing equivariance a lot.",
    "sensitivity": "Fig. 5: any partition loss (> 0) beats none, early and at convergence; above "
                   "0.05 the early reward drops; the final reward hardly depends on the "
                   "coefficient.",
    "agents": "Table 2: HEPN is best at every N and stable as N grows; the baselines degrade "
              "with N (Collection collapses).",
    "behaviour": "Table 3: HEPN gathers fastest (Rendezvous), stays closest to the evader "
                 "(Pursuit) and reaches pools fastest (Collection).",
}

METHOD_NAMES = {"hepn": "HEPN", "epn": "EPN", "hpn": "HPN", "gpn": "GPN", "mlp": "MLP",
                "esp": "ESP", "graphsage": "GraphSAGE", "gcs": "GCS"}
TASK_NAMES = {"rendezvous": "Rendezvous", "pursuit": "Pursuit", "collection": "Collection"}
TASK_INDEX = {"rendezvous": 0, "pursuit": 1, "collection": 2}
