task: {name: cabinet_opening}
