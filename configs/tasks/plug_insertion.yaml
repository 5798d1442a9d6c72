task: {name: plug_insertion}
