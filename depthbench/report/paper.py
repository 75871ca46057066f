"""What the paper reports (its Tables 1 and 2 and its parameter counts): the numbers the report sets beside the runs'.

Its Table 2 is Model 2 only, in normalised depth units (each map divided by its own maximum),
on a test set it does not name. ``PUBLISHED`` holds other papers' own results for a model we run
(Model 0, Eigen et al. 2014), in metres, each with the protocol it was measured under.
"""
TABLE1 = [  # epochs [start, end), learning rate, batch size
    {"start": 0, "end": 250, "lr": 1e-3, "batch_size": 4},
    {"start": 250, "end": 750, "lr": 1e-3, "batch_size": 16},
    {"start": 750, "end": 1750, "lr": 1e-4, "batch_size": 32},
]
TABLE2 = {  # (model, loss) -> metric -> value
    ("transfer", "rmse"): {"abs_rel": 0.1594, "rmse": 0.1158},
    ("transfer", "rmsle"): {"abs_rel": 0.1598, "rmse": 0.1156},
}
PARAMETERS = {"pure": 711_682, "transfer": 3_725_717}  # as Keras prints them (BatchNorm statistics included)
MODEL_NAMES = {"eigen2014": "Model 0 (Eigen et al. 2014)", "pure": "Model 1 (pure CNN)",
               "transfer": "Model 2 (transfer)"}
PUBLISHED = {  # model -> metric (metres) -> value, and the protocol those values were measured under
    "eigen2014": {
        "abs_rel": 0.215, "rmse": 0.907, "delta1": 0.611,
        "protocol": "Eigen et al. 2014's own NYU Depth v2 result (coarse + fine, their Table 1): the official "
                    "654-image test split in metres, trained on the full training set (~120K raw frames of the "
                    "249 training scenes, not a 32-image subset), coarse then fine, scale-invariant loss λ = 0.5",
    },
}
LOSS_NAMES = {"rmse": "RMSE", "rmsle": "RMSLE", "silog": "SILog"}


def model_name(name: str) -> str:
    """A model option's name in reports: the paper's for its models, the option's own for any other."""
    return MODEL_NAMES.get(name, name)


def loss_name(name: str) -> str:
    return LOSS_NAMES.get(name, name)
